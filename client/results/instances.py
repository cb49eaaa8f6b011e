"""The instances of an evaluation: ``SPEC`` strings resolved to shipped names or ``.npz`` files, their MDPs, and
what the store keeps about each (name, domain, fluents, a fingerprint of the dynamics)."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from client.results.store import InstanceRecord, StoreError
from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP, RewardTerm, Transition

COLLECTION = "ippc2011"


@dataclass(frozen=True)
class InstanceRef:
    """An instance to evaluate: ``source`` is a shipped instance name or the path of a saved ``.npz`` FactoredMDP."""

    source: str

    @property
    def is_file(self) -> bool:
        return self.source.endswith(".npz")


def parse_instance_spec(spec: str) -> list[InstanceRef]:
    """Resolve ``SPEC`` to instances, in order, without duplicates.

    Items are comma separated: ``ippc2011`` (all shipped), ``sysadmin`` (its ten instances), ``sysadmin:1-3``,
    ``sysadmin:2`` and bare numbers/ranges continuing the previous domain (``sysadmin:1,3,5-6``), the same
    numbers in every domain (``ippc2011:1,5,10``), full names
    (``sysadmin_inst_mdp__3``) and ``.npz`` files written by ``ippc compile -o``.
    """
    from planner.rddl import catalog

    domains = catalog.domains()
    by_domain: dict[str, dict[int, str]] = {}
    for name in catalog.names():
        files = catalog.find(name)
        by_domain.setdefault(files.domain, {})[files.index] = name

    def bad(item: str, why: str) -> UsageError:
        return UsageError(f"instance spec {spec!r}: {why} in {item!r}; use {COLLECTION}, a domain "
                          f"({', '.join(domains)}), DOMAIN:1-10, DOMAIN:1,3,5, {COLLECTION}:1,5, a full instance name "
                          f"such as sysadmin_inst_mdp__3, or a .npz file")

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
    for item in items:
        if item == COLLECTION:
            out += catalog.names()
            current = None
        elif item in domains:
            out += list(by_domain[item].values())
            current = item
        elif ":" in item:
            domain, _, rest = item.partition(":")
            if domain != COLLECTION and domain not in domains:
                raise bad(item, f"unknown domain {domain!r}")
            current = domain
            out += [name for d in (domains if domain == COLLECTION else [domain]) for name in indices(item, d, rest)]
        elif re.fullmatch(r"\d+(-\d+)?", item):
            if current is None:
                raise bad(item, "an instance number without a domain before it")
            out += [name for d in (domains if current == COLLECTION else [current]) for name in indices(item, d, item)]
        elif item.endswith(".npz"):
            if not Path(item).is_file():
                raise bad(item, f"no such file {item!r}")
            out.append(str(Path(item).resolve()))
        elif item in by_domain.get(item.split("_inst_mdp__")[0], {}).values():
            out.append(item)
        else:
            raise bad(item, "an unknown domain or instance")
    return [InstanceRef(source) for source in dict.fromkeys(out)]


def load_mdp(ref: InstanceRef) -> FactoredMDP:
    """Compile a shipped instance or load a ``.npz`` file."""
    from planner.mdp import FactoredMDP
    from planner.rddl import catalog

    return FactoredMDP.load(ref.source) if ref.is_file else catalog.load(ref.source)


def instance_name(ref: InstanceRef, mdp: FactoredMDP) -> str:
    """The name episodes are stored under: the shipped name, or the MDP's own name for a file."""
    return mdp.name if ref.is_file else ref.source


def fingerprint(mdp: FactoredMDP) -> str:
    """sha256 of what the simulation depends on: state fluents and cardinalities, flat actions, initial state,
    horizon, discount, and every transition and reward table (parents, action classes, values).

    Names, metadata (file paths, compile statistics) and invariants are left out, so a compiler change that only
    touches those, or another install location, does not change it.
    """
    digest = hashlib.sha256()
    header = {"states": list(mdp.state_names), "actions": list(mdp.action_fluents), "horizon": mdp.horizon,
              "discount": mdp.discount}
    digest.update(json.dumps(header, sort_keys=True).encode())
    arrays: list[np.ndarray] = [mdp.cardinality.astype(np.int64), mdp.actions.astype(np.uint8),
                                mdp.init_state.astype(np.int64)]
    parts: list[Transition | RewardTerm] = [*mdp.transitions, *mdp.rewards]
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

    domain = mdp.domain if ref.is_file else catalog.find(ref.source).domain
    return InstanceRecord(instance_name(ref, mdp), ref.source if ref.is_file else "catalog", domain,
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
