"""ARollout against the brute-force value of "first action, then uniformly random" where the product is exact."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.arollout import ARolloutAgent
from planner.mdp import FactoredMDP, RewardTerm
from tests.agents.mdps import flat_model, independent_mdp, one_variable_mdp, random_factored_mdp, random_rollout_q


def shifted(mdp: FactoredMDP, constant: float) -> FactoredMDP:
    """The same MDP with ``constant`` added to R(s, a) (on its first reward term)."""
    first = mdp.rewards[0]
    terms = (RewardTerm(first.parents, first.action_class, first.table + constant),) + mdp.rewards[1:]
    return dataclasses.replace(mdp, rewards=terms)


@pytest.mark.parametrize("seed", range(4))
def test_one_variable_scores_are_exact(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = one_variable_mdp(rng, n_values=5, n_actions=4, horizon=7)
    flat = flat_model(mdp)
    agent = ARolloutAgent(mdp, lookahead=4)
    for state in range(5):
        for steps_left in (1, 2, 4, 7):
            k = min(4, steps_left)
            q = random_rollout_q(flat, k)[flat.index([state])]
            np.testing.assert_allclose(agent.scores(np.array([state]), k), q, atol=1e-10)
            action = agent.act([state], steps_left)
            assert q[action] == pytest.approx(q.max(), abs=1e-9)
            assert agent.last.value == pytest.approx(q.max(), abs=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_independent_variables_scores_are_exact(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    mdp = independent_mdp(rng, (2, 3, 4), n_actions=3, horizon=5)
    flat = flat_model(mdp)
    agent = ARolloutAgent(mdp, lookahead=5)
    for s in rng.choice(len(flat.states), size=6, replace=False):
        q = random_rollout_q(flat, 5)[s]
        np.testing.assert_allclose(agent.scores(flat.states[s], 5), q, atol=1e-10)


def test_constant_reward_shift_changes_no_choice() -> None:
    rng = np.random.default_rng(7)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=4, max_parents=2, horizon=6)
    base, moved = ARolloutAgent(mdp, lookahead=4), ARolloutAgent(shifted(mdp, 13.5), lookahead=4)
    flat = flat_model(mdp)
    for state in flat.states:
        for steps_left in (1, 3, 6):
            assert base.act(state, steps_left) == moved.act(state, steps_left)
            k = min(4, steps_left)
            assert moved.last.value == pytest.approx(base.last.value + 13.5 * k, abs=1e-9)


def test_registry_and_bad_input() -> None:
    rng = np.random.default_rng(3)
    mdp = one_variable_mdp(rng, n_values=3, n_actions=2)
    agent = build_agent("arollout", mdp, lookahead="3")
    assert agent.config["lookahead"] == 3
    with pytest.raises(ValueError, match=r"state has shape \(2,\), expected \(1,\)"):
        agent.act([0, 1], 3)
    with pytest.raises(ValueError, match="outside 0..2"):
        agent.act([3], 3)
    with pytest.raises(AgentError, match="lookahead.*below the minimum"):
        build_agent("arollout", mdp, lookahead=0)
    with pytest.raises(AgentError, match="unknown option"):
        build_agent("arollout", mdp, updates=3)


@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1", "elevators_inst_mdp__1"])
def test_two_step_scores_match_the_exact_solver_on_real_instances(name: str) -> None:
    """With two decisions the product approximation is exact (next-state variables are independent given (s, a)),
    so ARollout must equal R(s, a) + E[mean_a' R(s', a')] computed by the exact solver's dense machinery."""
    from planner.agents.exact import solver_for
    from planner.rddl import catalog
    from planner.simulator import Simulator

    mdp = catalog.load(name)
    solver = solver_for(mdp)
    agent = ARolloutAgent(mdp, lookahead=2)
    sim, state = Simulator(mdp, 1), mdp.init_state
    for t in range(4):
        index = np.array([solver.space.index(state)])
        expected = solver.rewards[index[0]] + solver.expected_next(solver.rewards.mean(axis=1), index)[0,
                                                                                                    solver.signature]
        np.testing.assert_allclose(agent.scores(state, 2), expected, atol=1e-9)
        np.testing.assert_allclose(agent.scores(state, 1), [mdp.reward(state, a) for a in range(mdp.n_actions)],
                                   atol=1e-12)
        state, _ = sim.step(state, agent.act(state, 2), t)
