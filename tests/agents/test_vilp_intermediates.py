"""VI LP on MDPs with deterministic intermediate variables: their marginals and tables join every slice's LP.

On a chain per slice (``tree_mdp``) the LP is the exact occupancy LP, so it equals backward induction on the MDP with
the intermediate folded into the tables (``compose``); on the loopy OR tree it still bounds the exact optimum (the
exact agent composes the intermediates). An MDP without intermediates builds the LP of earlier versions.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.base import AgentError
from planner.agents.exact import ExactSolver
from planner.agents.vilp import VILPAgent
from planner.rddl import repository
from tests.agents.intermediates import compose, or_tree_mdp, side_by_side, tree_mdp
from tests.agents.mdps import expected_q, flat_model
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit

TOL = 1e-6


@pytest.mark.parametrize("coupled", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_chain_lp_equals_backward_induction_on_the_folded_mdp(coupled: bool, seed: int) -> None:
    mdp = tree_mdp(np.random.default_rng(seed), coupled)
    folded = compose(mdp)
    flat = flat_model(folded)
    agent, reference = VILPAgent(mdp), VILPAgent(folded)
    for steps in (1, 2, 4):
        for x in range(int(mdp.cardinality[0])):
            state = np.array([x])
            values, log = agent.lp_values(state, steps)
            assert log["failed_solves"] == 0
            np.testing.assert_allclose(values, expected_q(flat, steps)[flat.index(state)], atol=TOL)
            np.testing.assert_allclose(values, reference.lp_values(state, steps)[0], atol=TOL)


@pytest.mark.parametrize("seed", range(3))
def test_or_tree_lp_bounds_the_exact_optimum(seed: int) -> None:
    mdp = or_tree_mdp(np.random.default_rng(seed), k=5, horizon=5)
    exact = ExactSolver(mdp)
    agent = VILPAgent(mdp, prune=False)
    rng = np.random.default_rng(seed + 10)
    for state in [mdp.init_state, *rng.integers(2, size=(3, mdp.n_states))]:
        for steps in (2, 3, 5):
            values, log = agent.lp_values(state, steps)
            assert log["failed_solves"] == 0
            assert np.all(values >= exact.q_values(state, steps) - TOL)


def test_or_tree_agent_plays_an_action_whose_bound_is_the_best() -> None:
    mdp = or_tree_mdp(np.random.default_rng(1), k=5, horizon=5)
    agent = VILPAgent(mdp, prune=False, solve_ties=True)
    action = agent.act(mdp.init_state, 4)
    assert agent.last.value == pytest.approx(np.nanmax(agent.last_values), abs=1e-9)
    assert agent.last_values[action] == pytest.approx(agent.last.value, abs=1e-9)


@pytest.mark.parametrize("options, mdp_options, match", [
    ({}, {"stochastic_root": True}, "the stochastic intermediate y"),
    ({"leaf": "exact"}, {}, "intermediates and leaf=exact"),
])
def test_stochastic_intermediates_and_leaves_are_refused_by_name(options: dict[str, object],
                                                                mdp_options: dict[str, object], match: str) -> None:
    with pytest.raises(AgentError, match=f"agent vilp supports only deterministic intermediates.*{match}"):
        VILPAgent(or_tree_mdp(np.random.default_rng(0), **mdp_options), **options)


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_decomposed_tireworld_plays_as_the_whole_one() -> None:
    """triangle_tireworld 1 with a low table limit (3 intermediates) against its whole compilation: a seeded episode
    with the same decisions and LP values."""
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    a, b = VILPAgent(whole, lookahead=4), VILPAgent(parts, lookahead=4)
    for ours, theirs in side_by_side(whole, a, b):
        assert (ours.value is None) == (theirs.value is None)
        if ours.value is not None:
            assert theirs.value == pytest.approx(ours.value, abs=1e-8)
