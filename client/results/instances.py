"""The instances of an evaluation and of every command: ``SPEC`` strings resolved to shipped names, ``.npz`` files or
RDDL files (a domain file and its instance file), their MDPs, and what the store keeps about each (name, domain,
fluents, a fingerprint of the dynamics)."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from client.results.store import InstanceRecord, StoreError
from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP, RewardTerm, Transition

COLLECTION = "ippc2011"
RDDL_PAIR = "\n"  # separates the domain file from the instance file in the source of an RDDL pair


@dataclass(frozen=True)
class InstanceRef:
    """An instance: ``source`` is a shipped instance name, the path of a saved ``.npz`` FactoredMDP, or an RDDL pair
    (the absolute paths of a domain file and its instance file joined by ``RDDL_PAIR``, see ``rddl_pair``)."""

    source: str

    @property
    def is_file(self) -> bool:
        """A compiled ``.npz`` file (served to a daemon with ``--mdp``)."""
        return self.source.endswith(".npz")

    @property
    def rddl_files(self) -> tuple[str, str] | None:
        """The domain and instance file of an RDDL pair, else None."""
        domain, sep, instance = self.source.partition(RDDL_PAIR)
        return (domain, instance) if sep else None

    @property
    def is_named(self) -> bool:
        """A shipped instance, compiled from its name wherever it is needed (a daemon included)."""
        return not self.is_file and self.rddl_files is None


def rddl_pair(domain: str | Path, instance: str | Path) -> InstanceRef:
    """The instance of a domain file and an instance file; a clear error when either is missing."""
    for path in (domain, instance):
        if not Path(path).is_file():
            raise UsageError(f"no such RDDL file {str(path)!r}")
    return InstanceRef(f"{Path(domain).resolve()}{RDDL_PAIR}{Path(instance).resolve()}")


def resolve_instance(tokens: Sequence[str]) -> InstanceRef:
    """The instance of a command line: ``NAME`` (shipped), ``FILE.npz`` or ``DOMAIN.rddl INSTANCE.rddl``."""
    if len(tokens) == 2:
        return rddl_pair(*tokens)
    if len(tokens) != 1:
        raise UsageError(f"expected an instance name, a compiled .npz file, or a domain file and an instance file; "
                         f"got {len(tokens)} arguments")
    (token,) = tokens
    if token.endswith(".rddl"):
        raise UsageError(f"{token!r}: give the domain file and the instance file (DOMAIN.rddl INSTANCE.rddl)")
    if token.endswith(".npz") and not Path(token).is_file():
        raise UsageError(f"no such file {token!r}")
    return InstanceRef(token)


def parse_instance_spec(spec: str) -> list[InstanceRef]:
    """Resolve ``SPEC`` to instances, in order, without duplicates.

    Items are comma separated: ``ippc2011`` (all shipped), ``sysadmin`` (its ten instances), ``sysadmin:1-3``,
    ``sysadmin:2`` and bare numbers/ranges continuing the previous domain (``sysadmin:1,3,5-6``), the same
    numbers in every domain (``ippc2011:1,5,10``), full names
    (``sysadmin_inst_mdp__3``), ``.npz`` files written by ``ippc compile -o``, and RDDL files in pairs: an item
    ending in ``.rddl`` is a domain file and the next item its instance file (``domain.rddl,instance.rddl``). With the
    optional ``rddlrepository`` package the same forms take its collections and domains (``ippc2014``,
    ``ippc2018:1,5``, ``ippc2018/academic_advising:1-3``) and its own names (``AcademicAdvising_ippc2018:1``).
    """
    from planner.rddl import catalog, repository

    domains = catalog.domains()
    by_domain: dict[str, dict[int, str]] = {}
    for name in catalog.names():
        files = catalog.find(name)
        by_domain.setdefault(files.domain, {})[files.index] = name
    collections = {COLLECTION: domains}
    heads = {item.strip().split(":")[0] for item in spec.split(",")
             if not item.strip().endswith((".rddl", ".npz"))}            # files: their paths hold "/" too
    if any("/" in head or head in repository.COLLECTIONS for head in heads):  # the optional repository, if asked
        for key, entry in repository.domains().items():
            by_domain[key] = {k: entry.name(k) for k in entry.indices}
            collections.setdefault(entry.collection, []).append(key)

    def bad(item: str, why: str) -> UsageError:
        return UsageError(f"instance spec {spec!r}: {why} in {item!r}; use {COLLECTION}, a domain "
                          f"({', '.join(domains)}), DOMAIN:1-10, DOMAIN:1,3,5, {COLLECTION}:1,5, a full instance name "
                          f"such as sysadmin_inst_mdp__3, a .npz file, DOMAIN.rddl,INSTANCE.rddl, or with "
                          f"rddlrepository ippc2014, ippc2018:1, ippc2018/academic_advising:1-5")

    def indices(item: str, domain: str, text: str) -> list[str]:
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", text.strip())
        if not match:
            raise bad(item, f"{text!r} is not an instance number or range")
        low, high = int(match.group(1)), int(match.group(2) or match.group(1))
        if low > high:
            raise bad(item, f"the range {low}-{high} is empty")
        known = by_domain[domain]
        missing = [k for k in range(low, high + 1) if k not in known]
        if missing:
            raise bad(item, f"{domain} has no instance {missing[0]} (it has {min(known)}-{max(known)})")
        return [known[k] for k in range(low, high + 1)]

    out: list[str] = []
    current: str | None = None
    items = [item.strip() for item in spec.split(",")]
    if not spec.strip() or any(not item for item in items):
        raise bad(spec, "an empty item")
    pending_domain: str | None = None  # the domain file of an RDDL pair, waiting for its instance file
    for item in items:
        if pending_domain is not None:
            if not item.endswith(".rddl"):
                raise bad(pending_domain, "a domain file without its instance file after it")
            try:
                out.append(rddl_pair(pending_domain, item).source)
            except UsageError as exc:
                raise bad(item, str(exc)) from None
            pending_domain = None
        elif item.endswith(".rddl"):
            pending_domain = item
        elif item in collections:
            out += [name for d in collections[item] for name in by_domain[d].values()]
            current = None
        elif item in by_domain:
            out += list(by_domain[item].values())
            current = item
        elif ":" in item and repository.looks_like_repository_name(item) and item.split(":")[0] not in by_domain:
            out.append(catalog.find(item).name)  # the repository's own name (AcademicAdvising_ippc2018:1)
            current = None
        elif ":" in item:
            domain, _, rest = item.partition(":")
            if domain not in collections and domain not in by_domain:
                raise bad(item, f"unknown domain {domain!r}")
            current = domain
            out += [name for d in collections.get(domain, [domain]) for name in indices(item, d, rest)]
        elif re.fullmatch(r"\d+(-\d+)?", item):
            if current is None:
                raise bad(item, "an instance number without a domain before it")
            out += [name for d in collections.get(current, [current]) for name in indices(item, d, item)]
        elif item.endswith(".npz"):
            if not Path(item).is_file():
                raise bad(item, f"no such file {item!r}")
            out.append(str(Path(item).resolve()))
        elif item in by_domain.get(item.split("_inst_mdp__")[0], {}).values():
            out.append(item)
        else:
            raise bad(item, "an unknown domain or instance")
    if pending_domain is not None:
        raise bad(pending_domain, "a domain file without its instance file after it")
    return [InstanceRef(source) for source in dict.fromkeys(out)]


def load_mdp(ref: InstanceRef) -> FactoredMDP:
    """Compile a shipped instance or an RDDL pair, or load a ``.npz`` file."""
    from planner.mdp import FactoredMDP
    from planner.rddl import catalog, compile_files

    if ref.is_file:
        return FactoredMDP.load(ref.source)
    files = ref.rddl_files
    return compile_files(*files) if files is not None else catalog.load(ref.source)


def instance_name(ref: InstanceRef, mdp: FactoredMDP) -> str:
    """The name episodes are stored under: the shipped name, or the MDP's own name for a file."""
    return ref.source if ref.is_named else mdp.name


def fingerprint(mdp: FactoredMDP) -> str:
    """sha256 of what the simulation depends on: state fluents and cardinalities, flat actions, initial state,
    horizon, discount, and every transition, reward and intermediate table (parents, action classes, values).

    Names, metadata (file paths, compile statistics) and invariants are left out, so a compiler change that only
    touches those, or another install location, does not change it.
    """
    digest = hashlib.sha256()
    header = {"states": list(mdp.state_names), "actions": list(mdp.action_fluents), "horizon": mdp.horizon,
              "discount": mdp.discount}
    digest.update(json.dumps(header, sort_keys=True).encode())
    arrays: list[np.ndarray] = [mdp.cardinality.astype(np.int64), mdp.actions.astype(np.uint8),
                                mdp.init_state.astype(np.int64)]
    parts: list[Transition | RewardTerm] = [*mdp.transitions, *mdp.rewards, *mdp.intermediates]  # none: as before
    for part in parts:
        arrays += [np.asarray(part.parents, dtype=np.int64), part.action_class.astype(np.int64),
                   part.table.astype(np.float64)]
    for array in arrays:
        digest.update(repr(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def instance_record(ref: InstanceRef, mdp: FactoredMDP) -> InstanceRecord:
    """What the store keeps about an instance; a shipped one is filed under its catalog domain (``sysadmin``)."""
    from planner.rddl import catalog

    domain = catalog.find(ref.source).domain if ref.is_named else mdp.domain
    return InstanceRecord(instance_name(ref, mdp), "catalog" if ref.is_named else ref.source, domain,
                          mdp.horizon, mdp.state_names, fingerprint(mdp))


def load_stored_instance(record: InstanceRecord) -> tuple[FactoredMDP, str | None]:
    """The MDP of a stored instance as it compiles now, and a warning when its fingerprint changed since."""
    mdp = load_mdp(InstanceRef(record.name if record.source == "catalog" else record.source))
    if tuple(mdp.state_names) != record.state_names or mdp.horizon != record.horizon:
        raise StoreError(f"instance {record.name} now compiles to other state fluents or another horizon than the "
                         "store's episodes were played on; replay them with the code version that produced them")
    now = fingerprint(mdp)
    if now != record.fingerprint:
        return mdp, (f"instance {record.name} now compiles to a different MDP than the one the store's episodes were "
                     f"played on (fingerprint {now[:12]} vs {record.fingerprint[:12]}); replaying with the current one")
    return mdp, None
