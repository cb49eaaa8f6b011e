"""The IPPC 2014 and 2018 instances of the ``rddlrepository`` package (the pyRDDLGym project's archive, MIT), an
optional extra (``pip install -e '.[domains]'``), read where the package installed them (nothing is copied).

Names are ``<collection>/<domain>:<index>`` (``ippc2018/academic_advising:1``); the domain is the repository's
problem name in snake case without its ``_MDP`` / ``_ippcYYYY`` parts. The repository's own names with an instance
number (``AcademicAdvising_ippc2018:1``, ``TriangleTireworld_MDP_ippc2014:3``) name the same instances. Only the
fully observed (MDP) problems are listed; the IPPC 2011 ones are shipped with the project under their competition
names (``planner.rddl.catalog``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from planner.errors import IPPCError

COLLECTIONS = ("ippc2014", "ippc2018")
EXTRA = "pip install -e '.[domains]'"
_NAME = re.compile(r"^(?P<domain>[a-z0-9_]+/[a-z0-9_]+):(?P<index>\d+)$")
_OWN_NAME = re.compile(r"^(?P<problem>[A-Za-z0-9_]+):(?P<index>\d+)$")


class RepositoryUnavailableError(IPPCError, LookupError):
    """An instance of ``rddlrepository`` was asked for, but the package is not installed."""


@dataclass(frozen=True)
class RepositoryDomain:
    """One domain of the repository: ``key`` (``ippc2018/academic_advising``), the repository's ``problem`` name,
    its folder and its instance numbers."""

    key: str
    collection: str
    problem: str
    folder: Path
    indices: tuple[int, ...]

    def name(self, index: int) -> str:
        return f"{self.key}:{index}"


def snake_case(problem: str) -> str:
    """``AcademicAdvising_MDP_ippc2014`` -> ``academic_advising``."""
    camel = re.sub(r"_(MDP|ippc\d{4})$", "", re.sub(r"_ippc\d{4}$", "", problem))
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", camel).lower()


def available() -> bool:
    """Whether the ``rddlrepository`` package is installed."""
    import importlib.util

    return importlib.util.find_spec("rddlrepository") is not None


def _manager() -> Any:
    if not available():
        raise RepositoryUnavailableError(f"the IPPC 2014/2018 instances come from the optional rddlrepository "
                                         f"package, which is not installed; install it with {EXTRA}")
    from rddlrepository.core.manager import RDDLRepoManager

    return RDDLRepoManager()


@cache
def domains() -> dict[str, RepositoryDomain]:
    """Every MDP domain of the repository's IPPC 2014 and 2018 collections, by key, in name order."""
    manager = _manager()
    found: dict[str, RepositoryDomain] = {}
    for collection in COLLECTIONS:
        for problem in manager.list_problems_by_context(collection):
            if "_POMDP" in problem:
                continue
            info = manager.get_problem(problem)
            key = f"{collection}/{snake_case(problem)}"
            found[key] = RepositoryDomain(key, collection, problem, Path(info.loc),
                                          tuple(sorted(int(k) for k in info.list_instances())))
    return dict(sorted(found.items()))


def parse_name(name: str) -> tuple[RepositoryDomain, int] | None:
    """The domain and index ``name`` means (ours or the repository's own), None when it is not shaped like either;
    ``UnknownInstanceError``-style ``LookupError`` (via ``catalog``) is the caller's to raise for unknown ones."""
    match = _NAME.match(name)
    if match:
        domain = domains().get(match.group("domain"))
        return (domain, int(match.group("index"))) if domain is not None else None
    match = _OWN_NAME.match(name)
    if match:
        for domain in domains().values():
            if domain.problem == match.group("problem"):
                return domain, int(match.group("index"))
    return None


def looks_like_repository_name(name: str) -> bool:
    """Whether ``name`` has the shape of a repository name (so a missing package is the error to report)."""
    return bool(_NAME.match(name) or (_OWN_NAME.match(name) and re.search(r"_ippc\d{4}:", name)))
