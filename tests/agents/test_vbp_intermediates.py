"""VBP on MDPs with intermediate variables: each intermediate is a variable of its slice with its table as a factor.

Where the factor graph with the intermediate is a tree (one state variable x, an intermediate y of x, the dynamics
and rewards reading y), VBP is exact, so it equals the eps-smoothed recursion of the MDP with y folded into the
tables (``compose``), and VBP on that folded MDP; on a loopy MDP it runs and chooses a legal action. The sweep
schedule and leaves are refused by name.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.base import AgentError
from planner.agents.vbp import VBPAgent
from planner.rddl import repository
from tests.agents.intermediates import compose, or_tree_mdp, side_by_side, tree_mdp
from tests.agents.mdps import exponential_q, flat_model, maxent_q
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit

EXACT = {"normalize": False, "tol": 1e-10, "iterations": 400, "warm_start": False, "damping": 0.5}


@pytest.mark.parametrize("coupled", [False, True])
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("eps", [1.0, 0.2])
def test_tree_with_an_intermediate_is_the_smoothed_recursion_of_the_folded_mdp(coupled: bool, seed: int,
                                                                               eps: float) -> None:
    rng = np.random.default_rng(seed)
    mdp = tree_mdp(rng, coupled)
    folded = compose(mdp)
    flat, lam = flat_model(folded), 0.4
    agent = VBPAgent(mdp, lookahead=5, lam=lam, **EXACT, min_eps=eps, anneal=0)
    reference = VBPAgent(folded, lookahead=5, lam=lam, **EXACT, min_eps=eps, anneal=0)
    for state in range(4):
        action = agent.act([state], 6)
        q = exponential_q(flat, 5, lam, eps)[flat.index([state])]
        assert q[action] == pytest.approx(q.max(), abs=1e-9)                  # actions may tie (the same y)
        assert q[reference.act([state], 6)] == pytest.approx(q.max(), abs=1e-9)
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-7)
        assert agent.last.value == pytest.approx(reference.last.value, abs=1e-7)
        assert agent.last.converged


@pytest.mark.parametrize("coupled", [False, True])
def test_maxent_on_a_tree_with_an_intermediate_is_the_soft_recursion(coupled: bool) -> None:
    rng = np.random.default_rng(7)
    mdp = tree_mdp(rng, coupled)
    flat, alpha = flat_model(compose(mdp)), 0.5
    agent = VBPAgent(mdp, lookahead=4, mode="maxent", alpha=alpha, **EXACT)
    for state in range(4):
        action = agent.act([state], 6)
        q = maxent_q(flat, 4, alpha)[flat.index([state])]
        assert q[action] == pytest.approx(q.max(), abs=1e-9)


@pytest.mark.parametrize("options", [{"schedule": "sweep"}, {"preset": "paper"}, {"leaf": "exact"}])
def test_sweep_and_leaves_are_refused_by_name(options: dict[str, object]) -> None:
    with pytest.raises(AgentError, match="intermediate variables.*schedule=flood with leaf=none"):
        VBPAgent(or_tree_mdp(np.random.default_rng(0)), **options)


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_decomposed_tireworld_plays_as_the_whole_one() -> None:
    """triangle_tireworld 1 compiled with a low table limit (3 intermediates) against its whole compilation: the same
    decisions and values within 1e-3 along the first decisions of a seeded episode (loopy graphs of different shapes:
    not equal in general; all 200 decisions of 5 episodes agreed when measured, values within 4.5e-4)."""
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    a, b = VBPAgent(whole, lookahead=4), VBPAgent(parts, lookahead=4)
    for ours, theirs in side_by_side(whole, a, b, decisions=3):
        assert theirs.value == pytest.approx(ours.value, abs=1e-3)
