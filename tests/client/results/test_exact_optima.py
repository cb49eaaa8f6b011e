"""The shipped exact optima (client/results/data/ippc2011_exact_optima.csv) are what the exact solver computes.

Rows over the reachable states (``space`` = ``reachable``, bench/exact_optima.py --reachable) are recomputed by
tests/bench/test_reachable_regret.py."""

from __future__ import annotations

import csv
from importlib import resources

import pytest

from client.results.tables import OPTIMA_FILE, ippc2011_exact_optima
from planner.agents.exact import DEFAULT_MAX_STATES, optimal_value
from planner.rddl import catalog

RECOMPUTED_STATES = 6000  # rows up to this many states are solved again here (well under a second each)


def shipped_rows() -> list[dict[str, str]]:
    text = (resources.files("client.results") / "data" / OPTIMA_FILE).read_text()
    return list(csv.DictReader(text.splitlines()))


def test_every_row_names_a_shipped_instance_within_the_solver_limit() -> None:
    optima = ippc2011_exact_optima()
    rows = shipped_rows()
    assert len(optima) == len(rows) > 0
    for row in rows:
        name = f"{row['domain']}_inst_mdp__{row['instance']}"
        assert name in catalog.names()
        assert 0 < int(row["states"]) <= DEFAULT_MAX_STATES
        assert row["space"] in ("invariant", "reachable")
        assert row["command"].startswith("python bench/exact_optima.py")
        assert row["code_version"]


@pytest.mark.parametrize("row", [r for r in shipped_rows()
                                 if r["space"] == "invariant" and int(r["states"]) <= RECOMPUTED_STATES],
                         ids=lambda r: f"{r['domain']}_{r['instance']}")
def test_small_instances_recomputed(row: dict[str, str]) -> None:
    mdp = catalog.load(f"{row['domain']}_inst_mdp__{row['instance']}")
    value = optimal_value(mdp, mdp.init_state, mdp.horizon)
    assert ippc2011_exact_optima()[(row["domain"], int(row["instance"]))] == pytest.approx(value, rel=1e-12, abs=1e-9)
