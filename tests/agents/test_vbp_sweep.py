"""The fused slice solve of the sweep schedule (``planner.agents.vbp_sweep``) against the kernel's
(``VBPKernel.solve_slice``): the same updates of the same messages up to float rounding, slice by slice and for whole
decisions; where it applies and where the agent falls back to the kernel's."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from planner.agents import build_agent
from planner.agents.vbp import VBPAgent
from planner.agents.vbp_kernels import Messages
from planner.agents.vbp_sweep import SliceSolver
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from tests.agents.mdps import one_variable_mdp, random_factored_mdp


def _mid_run(mdp: FactoredMDP, lookahead: int, iterations: int) -> tuple[VBPAgent, Messages]:
    """An agent of the paper preset and its messages after ``iterations`` outer iterations (not converged)."""
    agent = VBPAgent(mdp, lookahead=lookahead, preset="paper", iterations=iterations)
    agent.fused_slices = False
    agent.reset(0)
    agent.act(mdp.init_state, mdp.horizon)
    assert agent._previous is not None
    return agent, agent._previous


def _assert_same_messages(a: Messages, b: Messages) -> None:
    np.testing.assert_allclose(a.nu, b.nu, rtol=0, atol=1e-10)
    for x, y in zip(a.mu, b.mu, strict=True):
        if x is not None:
            assert y is not None
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-10)


MDPS = {
    "sysadmin_1": lambda: catalog.load("sysadmin_inst_mdp__1"),
    "game_of_life_1": lambda: catalog.load("game_of_life_inst_mdp__1"),
    "random_binary": lambda: random_factored_mdp(np.random.default_rng(3), cardinality=(2, 2, 2, 2), n_actions=4,
                                                 max_parents=3, horizon=6),
    "random_ternary": lambda: random_factored_mdp(np.random.default_rng(4), cardinality=(3, 3, 3), n_actions=3,
                                                  horizon=6),
    "one_variable": lambda: one_variable_mdp(np.random.default_rng(5), n_values=4, n_actions=3, horizon=6),
}


@pytest.mark.parametrize("name", sorted(MDPS))
@pytest.mark.parametrize("child", [False, True])
def test_fused_slice_solve_is_the_kernels(name: str, child: bool) -> None:
    """Every slice of a lookahead-5 run, midway through the anneal (messages far from uniform), solved by both from
    the same messages: the same number of updates, messages to the parents, the action and the children within 1e-10
    (log units), the same last change within 1e-10. The tolerances are not 0: both may reach a fixed point where one
    computes a change of exactly 0 and the other 1e-16."""
    mdp = MDPS[name]()
    agent, msg = _mid_run(mdp, 5, 12)
    solver = SliceSolver(agent.kernel)
    for t in range(5):
        for max_updates, tol in ((1, 1e-12), (4, 1e-12), (50, 0.01)):
            mine, theirs = msg.copy(), msg.copy()
            f_kernel, n_kernel, c_kernel = agent.kernel.solve_slice(theirs, t, 0.05, max_updates, tol, child)
            f_fused, n_fused, c_fused = solver.solve(mine, t, 0.05, max_updates, tol, child)
            assert n_fused == n_kernel
            assert c_fused == pytest.approx(c_kernel, rel=1e-9, abs=1e-10)
            _assert_same_messages(mine, theirs)
            assert (f_fused is None) == (f_kernel is None) == (not child or t == 4)
            if f_kernel is not None:
                assert f_fused is not None
                np.testing.assert_allclose(f_fused, f_kernel, rtol=0, atol=1e-10)


@pytest.mark.parametrize("instance", ["sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1"])
@pytest.mark.parametrize("options", [{"iterations": 40}, {"iterations": 60, "readout": "last", "anneal": 30}])
def test_fused_decisions_are_the_kernels(instance: str, options: dict[str, Any]) -> None:
    """Four decisions of an episode (lookahead 4, a shortened paper schedule), each decided by both: the same
    action, outer iterations and slice updates, values within 1e-9 relative."""
    mdp = catalog.load(instance)
    agents = {}
    for fused in (False, True):
        agent = build_agent("vbp", mdp, lookahead=4, preset="paper", **options)
        assert isinstance(agent, VBPAgent)
        agent.fused_slices = fused
        agent.reset(0)
        agents[fused] = agent
    rng = np.random.default_rng(0)
    state = mdp.init_state
    for t in range(4):
        played = [(a.act(state, mdp.horizon - t), a.last) for a in (agents[False], agents[True])]
        (a0, d0), (a1, d1) = played
        assert a0 == a1 and d0.iterations == d1.iterations
        assert d0.extra["slice_updates"] == d1.extra["slice_updates"]
        assert d1.value == pytest.approx(d0.value, rel=1e-9)
        state = np.array([int(rng.integers(c)) for c in mdp.cardinality])


def test_agent_uses_the_fused_solve_where_it_applies() -> None:
    """Binary and one-variable MDPs (every variable takes every value) use the fused solve; a variable with fewer
    values than the largest, and MaxEnt, use the kernel's."""
    cases = {"sysadmin_1": True, "one_variable": True, "random_binary": True}
    for name, fused in cases.items():
        agent = VBPAgent(MDPS[name](), lookahead=3, preset="paper")
        assert (agent.slice_solve() != agent.kernel.solve_slice) == fused
    mixed = random_factored_mdp(np.random.default_rng(0), cardinality=(2, 3, 2), horizon=5)
    agent = VBPAgent(mixed, lookahead=3, preset="paper")
    assert agent.slice_solve() == agent.kernel.solve_slice
    maxent = VBPAgent(MDPS["sysadmin_1"](), lookahead=3, preset="paper", mode="maxent")
    assert not SliceSolver.supports(maxent.kernel)
    with pytest.raises(ValueError, match="SliceSolver"):
        SliceSolver(maxent.kernel)
