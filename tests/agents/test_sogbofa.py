"""The SOGBOFA-style conformant planner: optimal open-loop plans where they are the optimum, the paper's
reactivity-avoidance behaviour, invariance to reward shifts, anytime behaviour and option errors."""

from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np
import pytest

import tests.agents.mdps as mdps
from planner.agents import AgentError, build_agent
from planner.agents.arollout import ARolloutAgent
from planner.agents.sogbofa import SogbofaAgent, _first_best
from planner.mdp import FactoredMDP, RewardTerm
from planner.simulator import run_episode
from tests.agents.mdps import build_mdp, expected_q, flat_model, one_variable_mdp, random_factored_mdp


def conformant_optimum(mdp: FactoredMDP, state: np.ndarray, steps: int) -> float:
    """Brute force over every open-loop sequence of flat actions, propagating the exact joint belief."""
    flat = flat_model(mdp)
    start = np.zeros(len(flat.states))
    start[flat.index(state)] = 1.0
    best = -np.inf
    for plan in itertools.product(range(mdp.n_actions), repeat=steps):
        belief, total = start, 0.0
        for a in plan:
            total += belief @ flat.R[:, a]
            belief = belief @ flat.P[a]
        best = max(best, total)
    return float(best)


def shifted(mdp: FactoredMDP, constant: float) -> FactoredMDP:
    first = mdp.rewards[0]
    terms = (RewardTerm(first.parents, first.action_class, first.table + constant),) + mdp.rewards[1:]
    return dataclasses.replace(mdp, rewards=terms)


def corridor_mdp(length: int = 6, horizon: int = 8, trap: float = 0.3) -> FactoredMDP:
    """One variable: a corridor of ``length`` cells, actions stay / right / left (deterministic); staying in cell 0
    pays ``trap`` per step, the last cell pays 1 per step. The optimal plan walks right past the trap."""
    table = np.zeros((length, 3, length))
    for x in range(length):
        table[x, 0, x] = 1.0
        table[x, 1, min(x + 1, length - 1)] = 1.0
        table[x, 2, max(x - 1, 0)] = 1.0
    reward = np.zeros((length, 3))
    reward[0, :] = trap
    reward[-1, :] = 1.0
    return build_mdp("corridor", [length], [(0,)], [table], [((0,), reward)], 3, [0], horizon)


@pytest.mark.parametrize(("length", "horizon"), [(6, 8), (5, 9), (4, 4)])
def test_deterministic_corridor_gets_the_optimal_plan(length: int, horizon: int) -> None:
    mdp = corridor_mdp(length, horizon)
    flat = flat_model(mdp)
    agent = SogbofaAgent(mdp, lookahead=horizon)
    q = expected_q(flat, horizon)[0]
    action = agent.act([0], horizon)
    assert agent.last.value == pytest.approx(q.max(), abs=1e-9)
    assert q[action] == pytest.approx(q.max(), abs=1e-9)
    episode = run_episode(mdp, agent, 0)
    assert episode.total == pytest.approx(q.max(), abs=1e-9)


def test_deterministic_factored_mdps_mostly_optimal() -> None:
    """Deterministic plans of a deterministic MDP are scored exactly, so the value never exceeds the optimum; the
    local search (gradient ascent, restarts, polishing) reaches the optimum on most states (it is a local method)."""
    hits = total = 0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=4,
                                  deterministic=True)
        flat = flat_model(mdp)
        agent = SogbofaAgent(mdp, lookahead=4, restarts=6)
        q = expected_q(flat, 4)
        for s in range(len(flat.states)):
            action = agent.act(flat.states[s], 4)
            assert agent.last.value <= q[s].max() + 1e-9
            assert agent.last.value == pytest.approx(q[s, action], abs=1e-9) or agent.last.value < q[s, action]
            hits += agent.last.value >= q[s].max() - 1e-9
            total += 1
    assert hits >= 0.9 * total


@pytest.mark.parametrize("seed", range(3))
def test_one_variable_value_is_a_conformant_plan_value(seed: int) -> None:
    """For one variable the product approximation is exact, so the reported value is the true value of an open-loop
    plan: at most the brute-force conformant optimum, at least the uniform plan's value (the ascent is monotone)."""
    rng = np.random.default_rng(40 + seed)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=5)
    flat = flat_model(mdp)
    agent = SogbofaAgent(mdp, lookahead=5, restarts=4)
    arollout = ARolloutAgent(mdp, lookahead=5)
    for state in range(4):
        best = conformant_optimum(mdp, np.array([state]), 5)
        agent.act([state], 5)
        assert agent.last.value <= best + 1e-9
        assert agent.last.value >= arollout.scores(np.array([state]), 5).mean() - 1e-9
        assert agent.last.value <= expected_q(flat, 5)[state].max() + 1e-9


def test_reactivity_avoidance_collects_one_third() -> None:
    """The paper's MDP with its T = 7 time steps (x_1..x_7, six transitions): replanning every step, the conformant
    planner turns the knob down and collects 0.33, while the optimal reactive policy collects 1.0."""
    assert mdps.REACTIVITY_T == 6
    mdp = mdps.reactivity_mdp()
    agent = build_agent("sogbofa", mdp)
    exact = build_agent("exact", mdp)
    for seed in range(4):
        episode = run_episode(mdp, agent, seed)
        assert episode.total == pytest.approx(0.33)
        assert list(episode.actions[:5]) == [6] * 5
        assert run_episode(mdp, exact, seed).total == pytest.approx(1.0)


def test_constant_reward_shift_changes_no_choice() -> None:
    rng = np.random.default_rng(8)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=4, max_parents=2, horizon=6)
    other = shifted(mdp, -7.25)
    base, moved = SogbofaAgent(mdp, lookahead=4), SogbofaAgent(other, lookahead=4)
    for seed in range(3):
        a, b = run_episode(mdp, base, seed), run_episode(other, moved, seed)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.total - b.total == pytest.approx(7.25 * mdp.horizon)


def test_gradient_on_the_reactivity_mdp_matches_finite_differences() -> None:
    mdp = mdps.reactivity_mdp()
    agent = SogbofaAgent(mdp)
    rng = np.random.default_rng(0)
    plans = rng.dirichlet(np.ones(mdp.n_actions), size=(5, 1))
    mu0 = agent.model.point_marginals(np.array([2, 3, 1]))
    _, grad = agent.model.value_and_grad(mu0, plans)
    h = 1e-6
    for t, a in itertools.product(range(5), range(mdp.n_actions)):
        plus, minus = plans.copy(), plans.copy()
        plus[t, 0, a] += h
        minus[t, 0, a] -= h
        numeric = (agent.model.rollout(mu0, list(plus)) - agent.model.rollout(mu0, list(minus)))[0] / (2 * h)
        assert grad[t, 0, a] == pytest.approx(numeric, abs=1e-7)


def test_anytime_deadline_and_replay() -> None:
    rng = np.random.default_rng(9)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    agent = SogbofaAgent(mdp)
    action = agent.act(mdp.init_state, 6, deadline=time.monotonic() - 1.0)
    assert 0 <= action < mdp.n_actions and agent.last.iterations == 0
    agent.act(mdp.init_state, 6)
    assert agent.last.iterations > 0 and agent.last.converged
    first = run_episode(mdp, agent, 3)
    second = run_episode(mdp, SogbofaAgent(mdp), 3)
    np.testing.assert_array_equal(first.actions, second.actions)


def test_option_errors() -> None:
    mdp = one_variable_mdp(np.random.default_rng(1), n_values=3, n_actions=2)
    with pytest.raises(AgentError, match="step_size.*above the maximum"):
        build_agent("sogbofa", mdp, step_size=2.0)
    with pytest.raises(AgentError, match="updates.*below the minimum"):
        build_agent("sogbofa", mdp, updates=0)
    with pytest.raises(AgentError, match="restarts: 'many' is not a valid int"):
        build_agent("sogbofa", mdp, restarts="many")
    with pytest.raises(AgentError, match="warm_start: 'maybe' is not a valid bool"):
        build_agent("sogbofa", mdp, warm_start="maybe")
    agent = build_agent("sogbofa", mdp, updates="20", restarts=2)
    with pytest.raises(ValueError, match="outside 0..2"):
        agent.act([5], 2)


@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "elevators_inst_mdp__1"])
def test_short_lookahead_on_real_instances(name: str) -> None:
    """K = 1: the best immediate reward. K = 2: a deterministic two-step plan is scored exactly, so the value lies
    between ARollout's best score (first action, then uniform) and the optimum V*_2."""
    from planner.agents.exact import optimal_value
    from planner.rddl import catalog

    mdp = catalog.load(name)
    one, two = SogbofaAgent(mdp, lookahead=1), SogbofaAgent(mdp, lookahead=2)
    arollout = ARolloutAgent(mdp, lookahead=2)
    state = mdp.init_state
    one.act(state, 10)
    assert one.last.value == pytest.approx(max(mdp.reward(state, a) for a in range(mdp.n_actions)), abs=1e-12)
    two.act(state, 10)
    assert two.last.value <= optimal_value(mdp, state, 2) + 1e-9
    assert two.last.value >= arollout.scores(state, 2).max() - 1e-9


def test_rounding_level_ties_go_to_the_lowest_index() -> None:
    """Rounded plans and polish picks ignore differences below the score tolerance (symmetric actions whose values
    differ only by float rounding), and keep real differences."""
    x = np.array([[0.25, 0.5, 0.5 + 1e-15, 0.25], [0.1, 0.2, 0.3, 0.3 - 1e-6]])
    np.testing.assert_array_equal(_first_best(x, axis=1), [1, 2])
    np.testing.assert_array_equal(_first_best(np.array([[-100.0 * (1 + 1e-12), -100.0], [1.0, 2.0]]), axis=1),
                                  [0, 1])


@pytest.mark.parametrize("seed", range(3))
def test_marginals_are_the_best_restart_and_rounded_the_best_seed(seed: int) -> None:
    """``marginals`` (THTS's rollout plan): unrounded, a distribution per step with the relaxed value of the best
    restart optimized from the same start; rounded, one-hot rows scoring at least every constant plan and the
    rounding of the best restart; on the corridor the rounded plan's value is the conformant optimum."""
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    state, steps, n_a = np.asarray(mdp.init_state), 4, mdp.n_actions
    options = {"lookahead": steps, "updates": 5, "restarts": 2, "seed": seed}
    agent, twin = SogbofaAgent(mdp, **options), SogbofaAgent(mdp, **options)
    agent.reset(0)
    twin.reset(0)
    plans, values, _, _ = twin.optimize(state, steps, None)
    plan = agent.marginals(state, steps)
    assert plan.shape == (steps, n_a)
    np.testing.assert_allclose(plan.sum(axis=1), 1.0, atol=1e-12)
    assert plan.min() >= 0.0
    np.testing.assert_array_equal(plan, plans[:, int(np.argmax(values))])
    rounded = SogbofaAgent(mdp, **options)
    rounded.reset(0)
    one_hot = rounded.marginals(state, steps, rounded=True)
    assert set(np.unique(one_hot)) <= {0.0, 1.0} and np.all(one_hot.sum(axis=1) == 1.0)
    mu0, eye = rounded.model.point_marginals(state), np.eye(n_a)
    score = float(rounded.model.rollout(mu0, list(one_hot[:, None]))[0])
    others = [eye[[a] * steps] for a in range(n_a)] + [eye[_first_best(plan, axis=1)]]
    for other in others:
        assert score >= float(rounded.model.rollout(mu0, list(other[:, None]))[0]) - 1e-12
    corridor = corridor_mdp()
    walker = SogbofaAgent(corridor, lookahead=corridor.horizon, updates=5, restarts=2)
    walker.reset(0)
    start = np.asarray(corridor.init_state)
    best = walker.marginals(start, corridor.horizon, rounded=True)
    value = float(walker.model.rollout(walker.model.point_marginals(start), list(best[:, None]))[0])
    assert value == pytest.approx(conformant_optimum(corridor, start, corridor.horizon), abs=1e-9)
