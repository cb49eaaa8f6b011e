"""MFVI on MDPs with intermediate variables: mean-field variables of slices 1..K-1 with their (softened) tables as
factors of the slice, slice 0's computed from the observed state under each action.

On a chain per slice (``tree_mdp``) one decision is the exact posterior, equal to MFVI on the MDP with the
intermediate folded into the tables; on the OR tree (deterministic and stochastic root) every block update keeps
the bound from decreasing, the state and intermediate messages are its gradient, and the colouring separates an
intermediate from its parents.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.base import AgentError
from planner.agents.mfvi import MFVIAgent, colour_conflicts
from planner.rddl import repository
from tests.agents.intermediates import compose, or_tree_mdp, side_by_side, tree_mdp
from tests.agents.test_mfvi import assert_elbo_never_decreases, random_belief
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit


@pytest.mark.parametrize("coupled", [False, True])
def test_one_decision_equals_mfvi_on_the_folded_mdp_and_the_exact_posterior(coupled: bool) -> None:
    mdp = tree_mdp(np.random.default_rng(4), coupled)
    options = {"lookahead": 1, "soften": 1e-6, "tol": 1e-12, "iterations": 1000}
    agent, reference = MFVIAgent(mdp, **options), MFVIAgent(compose(mdp), **options)
    for x in range(int(mdp.cardinality[0])):
        agent.reset(0)
        reference.reset(0)
        action = agent.act([x], 5)
        assert action == reference.act([x], 5)
        assert agent.last.value == pytest.approx(reference.last.value, abs=1e-9)
        assert agent.last.extra["q_first"] == pytest.approx(reference.last.extra["q_first"], abs=1e-9)
        # q(a) ~ rho(y(x, a), a): the folded MDP's reward term read at x
        rho = reference.evidence.rho[0][x][reference.evidence.mdp.rewards[0].action_class]
        assert agent.last.value == pytest.approx(np.log(rho.mean()), abs=1e-4)
        assert agent.last.extra["q_first"] == pytest.approx(rho.max() / rho.sum(), abs=1e-4)
        assert rho[action] == rho.max()                 # ties broken by the seeded generator


def test_one_decision_on_the_or_tree_equals_mfvi_on_the_folded_mdp() -> None:
    """Three reward terms (mean field is not the exact posterior): slice 0's factors are the folded MDP's per flat
    action, so the whole inference is the same."""
    mdp = or_tree_mdp(np.random.default_rng(5), k=5)
    agent, reference = MFVIAgent(mdp, lookahead=1), MFVIAgent(compose(mdp), lookahead=1)
    for state in np.random.default_rng(6).integers(2, size=(6, mdp.n_states)):
        agent.reset(0)
        reference.reset(0)
        assert agent.act(state, 3) == reference.act(state, 3)
        assert agent.last.value == pytest.approx(reference.last.value, abs=1e-9)
        assert agent.last.extra["q_first"] == pytest.approx(reference.last.extra["q_first"], abs=1e-9)


@pytest.mark.parametrize("stochastic_root", [False, True])
def test_elbo_never_decreases_over_block_updates(stochastic_root: bool) -> None:
    mdp = or_tree_mdp(np.random.default_rng(1), k=5, stochastic_root=stochastic_root)
    agent = MFVIAgent(mdp, lookahead=4)
    rng = np.random.default_rng(2)
    state = np.array([1, 0, 0, 1, 0, 1])
    assert_elbo_never_decreases(agent, state, 4, rng, sweeps=10)


def test_messages_are_the_gradient_of_the_expected_log_factors() -> None:
    """Every colour block's message of a state or intermediate value on slices 1..K-1 equals d(ELBO)/d mu + log mu
    + 1, by central differences (slice 0's factors per action included)."""
    mdp = or_tree_mdp(np.random.default_rng(3), k=5, stochastic_root=True)
    agent = MFVIAgent(mdp, lookahead=3)
    b = random_belief(agent, np.array([0, 1, 0, 0, 1, 0]), 3, np.random.default_rng(4))
    rows = mdp.n_states + mdp.n_intermediates
    assert b.mu.shape[1] == rows
    eps, checked = 1e-6, set()
    for block in agent.model.blocks(3):
        if block.kind != "states":
            continue
        msg = agent.model.state_messages(b, block.slices, block.colour)
        for k, t in enumerate(block.slices):
            for i in block.variables:
                checked.add((int(t), int(i)))
                for v in range(2):
                    values = []
                    for step in (eps, -eps):
                        b.mu[t, i, v] += step
                        b.contractions = None
                        values.append(agent.model.elbo(b))
                        b.mu[t, i, v] -= step
                    b.contractions = None
                    numeric = (values[0] - values[1]) / (2 * eps)
                    assert msg[k, i, v] == pytest.approx(numeric + np.log(b.mu[t, i, v]) + 1.0, abs=1e-5)
    assert checked == {(t, i) for t in (1, 2) for i in range(rows)}


def test_colouring_separates_an_intermediate_from_its_parents() -> None:
    mdp = or_tree_mdp(np.random.default_rng(0), k=7, block=3)
    colour = colour_conflicts(mdp)
    n = mdp.n_states
    factors = [tr.parents for tr in mdp.transitions] + [t.parents for t in mdp.rewards] + \
        [tr.parents + (n + j,) for j, tr in enumerate(mdp.intermediates)]
    for members in factors:
        assert len({int(colour[p]) for p in members}) == len(members)


def test_leaves_are_refused_by_name() -> None:
    with pytest.raises(AgentError, match="agent mfvi: .* intermediate variables, which only leaf=none supports"):
        MFVIAgent(or_tree_mdp(np.random.default_rng(0)), leaf="exact")


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_decomposed_tireworld_plays_as_the_whole_one() -> None:
    """triangle_tireworld 1 with a low table limit (3 intermediates) against its whole compilation, lookahead 4: a
    seeded episode with the same decisions, bounds within 0.01 (slices 1..3 hold the intermediates as mean-field
    variables, so the bounds differ a little)."""
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    a, b = MFVIAgent(whole, lookahead=4), MFVIAgent(parts, lookahead=4)
    for ours, theirs in side_by_side(whole, a, b):
        assert theirs.value == pytest.approx(ours.value, abs=1e-2)
