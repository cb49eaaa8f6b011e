"""VBP with a leaf value (``planner.agents.leaf``): without one (``leaf=none``, the default) every decision is as
recorded (``tests/data/vbp_decisions/decisions.json``, recorded by this module's ``__main__`` from the code before
leaves existed; re-recorded for the signature kernel: the same actions and iterations, values within 1.3e-13 relative
of the first recording): the same action and iterations, and the value and the sum and sum of squares of every message
array within 1e-9 relative (a bitwise digest broke with numpy's own last-bit changes between releases); with one, the
value of the steps after the window changes the decision where it should.

Regenerate the recording only when VBP's behaviour is meant to change: ``python -m tests.agents.test_vbp_leaf``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.exact import solver_for
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator, run_episode
from tests.agents.mdps import build_mdp

RECORDING = Path(__file__).resolve().parent.parent / "data" / "vbp_decisions" / "decisions.json"
DECISIONS = 4
FLOOD = {"schedule": "flood", "iterations": 40, "anneal": 30, "damping": 0.8, "min_eps": 0.01, "lam": 0.3,
         "inner_iterations": 1, "tol": 1e-3}
# (instance, lookahead, options): both schedules, MaxEnt and a warm start, on a stochastic and a structured instance
CASES: tuple[tuple[str, int, dict[str, Any]], ...] = (
    ("sysadmin_inst_mdp__1", 4, FLOOD),
    ("sysadmin_inst_mdp__1", 4, {"preset": "paper", "iterations": 15}),
    ("elevators_inst_mdp__1", 4, FLOOD),
    ("elevators_inst_mdp__1", 3, {**FLOOD, "mode": "maxent", "alpha": 0.1}),
    ("crossing_traffic_inst_mdp__1", 4, {**FLOOD, "warm_start": True}),
)


def _summary(msg: Any) -> list[list[float]]:
    """[sum, sum of squares] of every message array of a VBP run (nu, F, B and the action messages), in order."""
    return [[float(np.sum(a)), float(np.sum(np.square(a)))] for a in [msg.nu, msg.F, msg.B, *msg.mu]
            if a is not None]


def record(instance: str, lookahead: int, options: dict[str, Any], **extra: Any) -> list[dict[str, Any]]:
    """The first ``DECISIONS`` decisions of episode seed 0: action, value, iterations, message summaries."""
    mdp = catalog.load(instance)
    agent = build_agent("vbp", mdp, lookahead=lookahead, **options, **extra)
    agent.reset(0)
    sim = Simulator(mdp, 0)
    state = sim.reset()
    out = []
    for t in range(DECISIONS):
        action = agent.act(state, mdp.horizon - t)
        out.append({"action": action, "value": float(agent.last.value), "iterations": agent.last.iterations,
                    "messages": _summary(agent._previous)})
        state, _ = sim.step(state, action, t)
    return out


def _key(instance: str, lookahead: int, options: dict[str, Any]) -> str:
    return json.dumps([instance, lookahead, options], sort_keys=True)


@pytest.mark.parametrize("case", CASES, ids=lambda case: f"{case[0]}-{case[1]}-{sorted(case[2].items())}")
def test_without_a_leaf_every_decision_and_message_is_as_recorded(case: tuple[str, int, dict[str, Any]]) -> None:
    assert build_agent("vbp", catalog.load(case[0]), **case[2]).config["leaf"] == "none"     # the default
    recorded = json.loads(RECORDING.read_text())[_key(*case)]
    played = record(*case, leaf="none")
    assert [(d["action"], d["iterations"]) for d in played] == [(d["action"], d["iterations"]) for d in recorded]
    for now, then in zip(played, recorded, strict=True):
        assert now["value"] == pytest.approx(then["value"], rel=1e-9, abs=1e-12)
        assert np.allclose(now["messages"], then["messages"], rtol=1e-9, atol=1e-9)


def chain_mdp(length: int = 6, horizon: int = 12, bonus: float = 0.2) -> FactoredMDP:
    """x in 0..length-1 starts at 0; action 0 stays (reward ``bonus`` short of the goal), action 1 advances; the
    goal x = length-1 pays 1 per step whatever the action. Its reward lies beyond any window shorter than the walk:
    the optimal plan walks (0 for length-1 steps, then 1 per step left), a short window stays (``bonus`` per step)."""
    x = np.arange(length)
    table = np.zeros((length, 2, length))
    table[x, 0, x] = 1.0
    table[x, 1, np.minimum(x + 1, length - 1)] = 1.0
    reward = np.where(x[:, None] == length - 1, 1.0, np.array([bonus, 0.0])[None, :])
    return build_mdp("chain", [length], [(0,)], [table], [((0,), reward)], n_actions=2, init_state=[0],
                     horizon=horizon)


@pytest.mark.parametrize("leaf", ["exact", "determinized"])
@pytest.mark.parametrize("options", [{}, {"preset": "paper", "iterations": 20}, {"mode": "maxent"}],
                         ids=["flood", "sweep", "maxent"])
def test_a_leaf_walks_to_a_reward_beyond_the_window(leaf: str, options: dict[str, Any]) -> None:
    mdp = chain_mdp()
    optimum = float(solver_for(mdp).q_values(mdp.init_state, mdp.horizon).max())
    assert optimum == pytest.approx(mdp.horizon - (6 - 1))                # walk 5 steps, then 1 per step: 7
    plain = build_agent("vbp", mdp, lookahead=3, **options)
    leafed = build_agent("vbp", mdp, lookahead=3, leaf=leaf, **options)
    assert plain.act(mdp.init_state, mdp.horizon) == 0                     # the window alone: stay for the bonus
    assert leafed.act(mdp.init_state, mdp.horizon) == 1                    # with the leaf: walk, as the optimum
    assert run_episode(mdp, plain, 0).total == pytest.approx(0.2 * mdp.horizon)
    assert run_episode(mdp, leafed, 0).total == pytest.approx(optimum)


def test_a_leaf_value_counts_the_steps_after_the_window() -> None:
    """One step from the goal, a window of one decision with the exact leaf values the rest of the horizon."""
    mdp = chain_mdp(length=2, horizon=5, bonus=0.0)
    agent = build_agent("vbp", mdp, lookahead=1, leaf="exact", lam=1e-4)
    assert agent.act(mdp.init_state, 5) == 1
    assert agent.last.value == pytest.approx(4.0, abs=1e-3)               # 0 now, then 1 for each of 4 steps


def test_leaf_kernels_share_the_plain_kernels_work_without_changing_it() -> None:
    """The kernels with a leaf reuse the plain kernel's layouts and work arrays: a window at the horizon after
    windows with a leaf decides bitwise as an agent that never had one."""
    mdp = catalog.load("elevators_inst_mdp__1")
    leafed = build_agent("vbp", mdp, lookahead=3, leaf="determinized")
    plain = build_agent("vbp", mdp, lookahead=3)
    state = mdp.init_state
    for steps_left in (mdp.horizon, mdp.horizon - 1):
        leafed.act(state, steps_left)
    base = leafed._kernels[0]
    assert len(leafed._kernels) == 3 and leafed.kernel is not base and leafed.kernel._scratch is base._scratch
    assert all(a is b for a, b in zip(leafed.kernel._layouts, base._layouts, strict=False))
    for steps_left in (3, 2):
        assert leafed.act(state, steps_left) == plain.act(state, steps_left)
        assert leafed.kernel is leafed._kernels[0]
        assert leafed.last.value == plain.last.value
        for a, b in zip([leafed._previous.nu, leafed._previous.F, leafed._previous.B, *leafed._previous.mu],
                        [plain._previous.nu, plain._previous.F, plain._previous.B, *plain._previous.mu], strict=True):
            assert (a is None and b is None) or np.array_equal(a, b)


def test_a_leaf_and_a_warm_start_are_refused() -> None:
    with pytest.raises(AgentError, match="warm_start needs leaf=none"):
        build_agent("vbp", chain_mdp(), leaf="exact", warm_start=True)


if __name__ == "__main__":
    RECORDING.write_text(json.dumps({_key(*case): record(*case) for case in CASES}, indent=1) + "\n")
