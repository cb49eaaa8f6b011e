"""CSVI on MDPs with intermediate variables: the plans' forward pass completes them at every step.

Its likelihood of a plan is the product-rule rollout of ``ForwardModel`` under the plan's one-hot actions (on the
loopy OR tree); on a chain per slice (``tree_mdp``) the whole inference equals CSVI on the MDP with the intermediate
folded into the tables.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.base import AgentError
from planner.agents.csvi import CSVIAgent, IntermediatePlans
from planner.rddl import repository
from tests.agents.intermediates import compose, or_tree_mdp, side_by_side, tree_mdp
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit


@pytest.mark.parametrize("stochastic_root", [False, True])
def test_plan_likelihood_is_the_forward_rollout_of_one_hot_actions(stochastic_root: bool) -> None:
    mdp = or_tree_mdp(np.random.default_rng(2), k=5, stochastic_root=stochastic_root)
    agent = CSVIAgent(mdp)
    assert isinstance(agent.plans, IntermediatePlans)
    rng = np.random.default_rng(5)
    plans = rng.integers(mdp.n_actions, size=(4, 6))
    state = rng.integers(2, size=mdp.n_states)
    model = agent.plans.model
    expected = [model.rollout(model.point_marginals(state), [np.eye(mdp.n_actions)[[a]] for a in plan])[0]
                for plan in plans.T]
    np.testing.assert_allclose(agent.likelihood(state, plans) * 4, expected, rtol=0, atol=1e-12)
    # every first action at slot 0, the other slots from each plan: the branch values
    branched = agent._branch_values(state, plans, 0)
    for a in range(mdp.n_actions):
        swapped = plans.copy()
        swapped[0] = a
        np.testing.assert_allclose(branched[:, a], agent.likelihood(state, swapped) * 4, rtol=0, atol=1e-12)


@pytest.mark.parametrize("coupled", [False, True])
def test_chain_inference_equals_csvi_on_the_folded_mdp(coupled: bool) -> None:
    mdp = tree_mdp(np.random.default_rng(4), coupled)
    agent, reference = CSVIAgent(mdp, lookahead=3), CSVIAgent(compose(mdp), lookahead=3)
    for x in range(int(mdp.cardinality[0])):
        agent.reset(0)
        reference.reset(0)
        action = agent.act([x], 5)
        assert action == reference.act([x], 5)
        assert agent.last.value == pytest.approx(reference.last.value, abs=1e-9)


def test_leaves_are_refused_by_name() -> None:
    with pytest.raises(AgentError, match="agent csvi: .* intermediate variables, which only leaf=none supports"):
        CSVIAgent(or_tree_mdp(np.random.default_rng(0)), leaf="exact")


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_decomposed_tireworld_plays_as_the_whole_one() -> None:
    """triangle_tireworld 1 with a low table limit (3 intermediates) against its whole compilation: a seeded episode
    with the same decisions and ELBOs."""
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    a, b = CSVIAgent(whole, lookahead=4), CSVIAgent(parts, lookahead=4)
    for ours, theirs in side_by_side(whole, a, b):
        assert theirs.value == pytest.approx(ours.value, abs=1e-9)
