"""The RDDL instances by name: the shipped ones by their competition names (``sysadmin_inst_mdp__3``), and those of
the optional ``rddlrepository`` package (``ippc2018/academic_advising:1``, ``planner.rddl.repository``).

Shipped files live in the ``rddl_domains`` package (``rddl_domains/ippc2011/<domain>/{domain,instanceK}.rddl``),
found through ``importlib.resources`` so that a plain non-editable ``pip install .`` finds them too.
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
from planner.rddl import repository

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP

COLLECTIONS = ("ippc2011",)
_NAME = re.compile(r"^(?P<domain>[a-z_]+)_inst_mdp__(?P<index>\d+)$")


class UnknownInstanceError(IPPCError, LookupError):
    """No shipped instance has that name; the message lists close matches."""


@dataclass(frozen=True)
class InstanceFiles:
    """Where one instance lives: ``name`` is the competition name (a repository instance: ``domain:index``, its
    ``domain`` the repository key ``ippc2018/academic_advising``)."""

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


def repository_names(domain: str | None = None) -> list[str]:
    """The instance names of the ``rddlrepository`` package (all, or of one domain key), ordered by domain and index;
    ``RepositoryUnavailableError`` when it is not installed."""
    return [d.name(k) for d in repository.domains().values() if domain in (None, d.key) for k in d.indices]


def _repository_files(name: str) -> InstanceFiles:
    parsed = repository.parse_name(name)
    if parsed is None:
        keys = list(repository.domains())
        close = difflib.get_close_matches(name.split(":")[0], keys, n=3, cutoff=0.6)
        hint = f"did you mean {', '.join(close)}?" if close else f"its domains are {', '.join(keys)}"
        raise UnknownInstanceError(f"unknown rddlrepository instance {name!r}; {hint}")
    domain, index = parsed
    if index not in domain.indices:
        raise UnknownInstanceError(f"unknown rddlrepository instance {name!r}: {domain.key} has instances "
                                   f"{min(domain.indices)}-{max(domain.indices)}")
    return InstanceFiles(domain.name(index), domain.collection, domain.key, index, domain.folder / "domain.rddl",
                         domain.folder / f"instance{index}.rddl")


def competition_index(name: str) -> int | None:
    """The instance number of a competition name (``sysadmin_inst_mdp__10`` -> 10), None for any other name."""
    match = _NAME.match(name)
    return int(match.group("index")) if match else None


def find(name: str) -> InstanceFiles:
    """The files of instance ``name``; ``UnknownInstanceError`` lists close matches otherwise."""
    index = _index()
    if name in index:
        return index[name]
    if repository.looks_like_repository_name(name):
        return _repository_files(name)
    close = difflib.get_close_matches(name, list(index), n=5, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; run 'ippc list' to see the {len(index)} instances"
    if competition_index(name) is None:
        hint += " (names look like sysadmin_inst_mdp__3, or ippc2018/academic_advising:1 with rddlrepository)"
    raise UnknownInstanceError(f"unknown instance {name!r}{hint}")


def load(name: str) -> FactoredMDP:
    """Compile instance ``name`` (shipped or of the repository) into a FactoredMDP."""
    files = find(name)
    from planner.rddl import compile_files

    return compile_files(files.domain_path, files.instance_path)
