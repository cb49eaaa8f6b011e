"""The shipped RDDL instances, addressed by their competition names (``sysadmin_inst_mdp__3``).

Files live in the ``rddl_domains`` package (``rddl_domains/ippc2011/<domain>/{domain,instanceK}.rddl``), found
through ``importlib.resources`` so that a plain non-editable ``pip install .`` finds them too.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from planner.errors import IPPCError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP

COLLECTIONS = ("ippc2011",)
_NAME = re.compile(r"^(?P<domain>[a-z_]+)_inst_mdp__(?P<index>\d+)$")


class UnknownInstanceError(IPPCError, LookupError):
    """No shipped instance has that name; the message lists close matches."""


@dataclass(frozen=True)
class InstanceFiles:
    """Where one shipped instance lives: ``name`` is the competition name."""

    name: str
    collection: str
    domain: str
    index: int
    domain_path: Path
    instance_path: Path


def _root() -> Path:
    return Path(str(resources.files("rddl_domains")))


@cache
def _index() -> dict[str, InstanceFiles]:
    found: dict[str, InstanceFiles] = {}
    for collection in COLLECTIONS:
        base = _root() / collection
        for domain_dir in sorted(p for p in base.iterdir() if p.is_dir()):
            for inst in domain_dir.glob("instance*.rddl"):
                index = int(inst.stem.removeprefix("instance"))
                name = f"{domain_dir.name}_inst_mdp__{index}"
                found[name] = InstanceFiles(name, collection, domain_dir.name, index,
                                            domain_dir / "domain.rddl", inst)
    return dict(sorted(found.items(), key=lambda kv: (kv[1].domain, kv[1].index)))


def names() -> list[str]:
    """Every shipped instance name, ordered by domain and index."""
    return list(_index())


def domains() -> list[str]:
    """The shipped domain names (``crossing_traffic``, ``elevators``, ...)."""
    return sorted({files.domain for files in _index().values()})


def find(name: str) -> InstanceFiles:
    """The files of instance ``name``; ``UnknownInstanceError`` lists close matches otherwise."""
    index = _index()
    if name in index:
        return index[name]
    close = difflib.get_close_matches(name, list(index), n=5, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; run 'ippc list' to see the {len(index)} instances"
    if not _NAME.match(name):
        hint += " (names look like sysadmin_inst_mdp__3)"
    raise UnknownInstanceError(f"unknown instance {name!r}{hint}")


def load(name: str) -> FactoredMDP:
    """Compile shipped instance ``name`` into a FactoredMDP."""
    files = find(name)
    from planner.rddl import compile_files

    return compile_files(files.domain_path, files.instance_path)
