"""The per-instance reference values the leaderboard scores against: IPPC 2011 floors, exact optima, user ceilings.

Every table is a CSV whose first three columns are ``domain,instance,<value>``; further columns (provenance: the
command, the code version, ...) are allowed and ignored here. Rows are keyed by (domain, instance number).

* ``client/results/data/ippc2011_min_rewards.csv`` (``min_reward``): the IPPC 2011 floors, the better of the noop and
  random baselines in the competition (source: ``client/results/data/README.md``).
* ``client/results/data/ippc2011_exact_optima.csv`` (``optimum``): V*_40 from the initial state, computed by the exact
  agent's backward induction, where it is known. Optional: without the file no instance has a known optimum.
* ``client/results/data/ippc2011_entropy.csv`` (``h_mdp``): the paper's normalized entropy H_MDP of every shipped
  instance (``planner.stochasticity``), which orders the plots' domain panels as in the paper's Figure 3; written by
  ``bench/paper/instance_entropy.py``.
* a user file given as ``--ceiling FILE`` (``ceiling``, or ``optimum`` so that an optima file can be passed as is).
"""

from __future__ import annotations

import csv
import io
import math
from importlib import resources
from pathlib import Path

from planner.errors import UsageError

InstanceKey = tuple[str, int]  # (domain, instance number)

FLOORS_FILE = "ippc2011_min_rewards.csv"
OPTIMA_FILE = "ippc2011_exact_optima.csv"
ENTROPY_FILE = "ippc2011_entropy.csv"


def read_table(text: str, value_columns: tuple[str, ...], source: str) -> dict[InstanceKey, float]:
    """``domain,instance,<value>[,...]`` rows -> {(domain, instance): value}, the value column being one of
    ``value_columns``; errors name the file and line."""
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader, [])]
    if len(header) < 3 or header[:2] != ["domain", "instance"] or header[2] not in value_columns:
        wanted = " or ".join(f"domain,instance,{v}" for v in value_columns)
        raise UsageError(f"{source}: the header must begin with {wanted}, got {','.join(header)}")
    table: dict[InstanceKey, float] = {}
    for line, row in enumerate(reader, start=2):
        if not any(cell.strip() for cell in row):
            continue
        try:
            key = (row[0].strip(), int(row[1]))
            value = float(row[2])
        except (IndexError, ValueError):
            raise UsageError(f"{source} line {line}: expected domain,integer instance,number, got "
                             f"{','.join(row)}") from None
        if not math.isfinite(value):
            raise UsageError(f"{source} line {line}: {header[2]} must be finite")
        if key in table:
            raise UsageError(f"{source} line {line}: {key[0]} instance {key[1]} appears twice")
        table[key] = value
    return table


def _shipped(name: str) -> str | None:
    resource = resources.files("client.results") / "data" / name
    return resource.read_text() if resource.is_file() else None


def ippc2011_floors() -> dict[InstanceKey, float]:
    """The shipped IPPC 2011 floors (``client/results/data/ippc2011_min_rewards.csv``)."""
    text = _shipped(FLOORS_FILE)
    assert text is not None, f"the package data {FLOORS_FILE} is missing: reinstall ippc-planner"
    return read_table(text, ("min_reward",), FLOORS_FILE)


def ippc2011_exact_optima() -> dict[InstanceKey, float]:
    """The shipped exact optima V*_40 (``client/results/data/ippc2011_exact_optima.csv``); empty without the file."""
    text = _shipped(OPTIMA_FILE)
    return {} if text is None else read_table(text, ("optimum",), OPTIMA_FILE)


def ippc2011_entropies() -> dict[InstanceKey, float]:
    """The shipped H_MDP of every IPPC 2011 instance (``client/results/data/ippc2011_entropy.csv``)."""
    text = _shipped(ENTROPY_FILE)
    assert text is not None, f"the package data {ENTROPY_FILE} is missing: reinstall ippc-planner"
    return read_table(text, ("h_mdp",), ENTROPY_FILE)


def domain_entropies(entropies: dict[InstanceKey, float]) -> dict[str, float]:
    """The mean H_MDP of each domain over its instances in ``entropies``."""
    per_domain: dict[str, list[float]] = {}
    for (domain, _), value in entropies.items():
        per_domain.setdefault(domain, []).append(value)
    return {domain: sum(values) / len(values) for domain, values in per_domain.items()}


def read_ceilings(path: str | Path) -> dict[InstanceKey, float]:
    """A user ceiling file ``domain,instance,ceiling`` (or ``optimum``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--ceiling: no such file {path} (give best, exact or a CSV domain,instance,ceiling)")
    return read_table(path.read_text(), ("ceiling", "optimum"), str(path))
