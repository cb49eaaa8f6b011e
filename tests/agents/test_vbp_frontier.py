"""VBP's defaults are the configuration the schedule bench's frontier supports (issue 10).

``tests/data/vbp_frontier/frontier.json`` is ``bench/vbp_schedule.py --frontier-out`` of the run its README gives
(game_of_life and sysadmin 1, 5, 10 at lookahead 9, the evaluation's seeds): per configuration its resolved options,
its IPPC-style score (the mean over the six instances of ``(mean - floor) / (best compared mean - floor)``) and
its median CPU seconds per decision. The rule the defaults follow: of the VBP configurations played there, the
best-scoring one that decides within ``BUDGET`` CPU seconds (median), the cost at which a 30-episode evaluation
of all 80 instances stays affordable on a 2-core machine. A change of VBP's defaults, or of any option's default,
fails here until the bench is rerun with the new ones.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from planner.agents.base import resolve_options
from planner.agents.vbp import VBPAgent

FRONTIER = Path(__file__).resolve().parents[1] / "data" / "vbp_frontier" / "frontier.json"
BUDGET = 1.0   # CPU seconds per decision (median)


@pytest.fixture(scope="module")
def run() -> dict[str, Any]:
    return json.loads(FRONTIER.read_text())


def vbp_configs(run: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {c["name"]: c for c in run["configs"] if c["agent"] == "vbp"}


def test_the_recorded_defaults_are_todays_defaults(run: dict[str, Any]) -> None:
    defaults = vbp_configs(run)["defaults"]
    current = resolve_options(VBPAgent, {})
    current.pop("lookahead", None)
    assert defaults["options"] == {}
    assert defaults["config"] == json.loads(json.dumps(current))


def test_the_defaults_score_best_of_the_affordable_vbp_configurations(run: dict[str, Any]) -> None:
    configs = vbp_configs(run)
    affordable = {name: c for name, c in configs.items() if c["cpu"] <= BUDGET}
    assert len(configs) >= 3 and "defaults" in affordable
    assert max(affordable, key=lambda name: affordable[name]["score"]) == "defaults"


def test_the_run_covers_the_stochastic_instances_at_lookahead_9(run: dict[str, Any]) -> None:
    assert run["lookahead"] == 9
    assert set(run["instances"]) == {f"{d}_inst_mdp__{i}" for d in ("game_of_life", "sysadmin") for i in (1, 5, 10)}
    for config in vbp_configs(run).values():
        assert set(config["instances"]) == set(run["instances"])
