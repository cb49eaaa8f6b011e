"""The exact solver against dense brute-force backward induction, on full and invariant-restricted state sets."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.agents import AgentError, build_agent, exact_factors
from planner.agents.exact import ExactAgent, ExactSolver, optimal_value, solver_for
from planner.agents.exact_space import StateSpace
from planner.mdp import FactoredMDP, Invariant
from planner.simulator import run_episode
from tests.agents.mdps import build_mdp, expected_q, flat_model, one_variable_mdp, random_factored_mdp

N_ACTIONS = 4


def invariant_mdp(rng: np.random.Generator, horizon: int = 5, leaky: bool = False) -> FactoredMDP:
    """x0..x2: a one-hot position (exactly one), moved deterministically by actions 1 (right) and 2 (left);
    x3, x4: a token in at most one of two cells, swapped by action 3 and lost when z == 0; x5 = z (3 values,
    stochastic, reads itself and x0); x6: boolean, stochastic, reads the position. ``leaky`` makes x0 turn on at
    random, which breaks the exactly-one invariant."""
    tables_pos = []
    for cell in range(3):
        tab = np.zeros((2, 2, 2, N_ACTIONS, 2))
        for bits in itertools.product((0, 1), repeat=3):
            for a in range(N_ACTIONS):
                here = bits.index(1) if sum(bits) == 1 else 0
                target = (here + (1 if a == 1 else -1 if a == 2 else 0)) % 3
                tab[bits + (a,)] = np.eye(2)[int(target == cell)]
        tables_pos.append(tab)
    if leaky:
        tables_pos[0] = 0.9 * tables_pos[0] + 0.1 * np.array([0.0, 1.0])
    tok = []
    for cell in range(2):
        tab = np.zeros((2, 2, 3, N_ACTIONS, 2))
        for d0, d1, z, a in itertools.product((0, 1), (0, 1), range(3), range(N_ACTIONS)):
            mine, other = (d0, d1) if cell == 0 else (d1, d0)
            on = 0 if z == 0 else (other if a == 3 else mine)
            if d0 and d1:
                on = 0
            tab[d0, d1, z, a] = np.eye(2)[on]
        tok.append(tab)
    z_table = rng.dirichlet(np.full(3, 0.8), size=(3, 2, N_ACTIONS))
    w_table = rng.dirichlet(np.ones(2), size=(2, 2, N_ACTIONS))
    rewards = [
        ((0,), np.repeat(rng.normal(size=(2, 1)), N_ACTIONS, axis=1)),
        ((2, 6), np.repeat(rng.normal(size=(2, 2, 1)), N_ACTIONS, axis=2)),
        ((3, 5), rng.normal(size=(2, 3, N_ACTIONS))),
        ((), np.array([0.0, -0.3, -0.3, -0.1])),
    ]
    parents = [(0, 1, 2)] * 3 + [(3, 4, 5)] * 2 + [(5, 0), (6, 1)]
    invariants = (Invariant("exactly_one", (0, 1, 2)), Invariant("at_most_one", (3, 4)))
    return build_mdp("invariant", [2, 2, 2, 2, 2, 3, 2], parents, tables_pos + tok + [z_table, w_table], rewards,
                     N_ACTIONS, [1, 0, 0, 1, 0, 1, 0], horizon, invariants)


def valid(mdp: FactoredMDP, state: np.ndarray) -> bool:
    return all((state[list(inv.members)].sum() == 1) if inv.kind == "exactly_one"
               else (state[list(inv.members)].sum() <= 1) for inv in mdp.invariants)


@pytest.mark.parametrize("seed", range(3))
def test_matches_brute_force_on_random_multivalued_mdps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 4, 2), n_actions=3, max_parents=3, horizon=6)
    flat = flat_model(mdp)
    solver = solver_for(mdp)
    assert solver.space.size == len(flat.states)
    for steps in (1, 2, 6):
        expected = expected_q(flat, steps)
        for s in range(0, len(flat.states), 5):
            state = flat.states[s]
            np.testing.assert_allclose(solver.q_values(state, steps), expected[s], atol=1e-10)
            assert optimal_value(mdp, state, steps) == pytest.approx(expected[s].max(), abs=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_matches_brute_force_on_invariant_restricted_states(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    mdp = invariant_mdp(rng, horizon=6)
    space = StateSpace(mdp, 10**6)
    assert space.size == 3 * 3 * 3 * 2
    flat = flat_model(mdp)
    valid_rows = [s for s, state in enumerate(flat.states) if valid(mdp, state)]
    assert len(valid_rows) == space.size
    assert sorted(map(tuple, space.states.tolist())) == sorted(map(tuple, flat.states[valid_rows].tolist()))
    agent = ExactAgent(mdp)
    for steps in (1, 3, 6):
        expected = expected_q(flat, steps)
        for s in valid_rows:
            np.testing.assert_allclose(agent.solver.q_values(flat.states[s], steps), expected[s], atol=1e-10)
    state = flat.states[valid_rows[7]]
    action = agent.act(state, 6)
    assert expected_q(flat, 6)[valid_rows[7], action] == pytest.approx(agent.last.value, abs=1e-12)
    assert agent.last.value == pytest.approx(expected_q(flat, 6)[valid_rows[7]].max(), abs=1e-10)


def test_signature_groups_and_greedy_orders_give_the_same_tables(monkeypatch: pytest.MonkeyPatch) -> None:
    """Splitting the signatures into groups (a small ``max_entries``) and the greedy elimination order (above
    ``_DP_BLOCKS``) change how the expectation is computed, never its value."""
    rng = np.random.default_rng(20)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2, 4), n_actions=5, max_parents=3, horizon=5)
    flat = flat_model(mdp)
    whole = ExactSolver(mdp)
    single = max(exact_factors.plan(whole.factors, whole.space.shape, np.array([u])).entries
                 for u in range(len(whole.representative)))
    split = ExactSolver(mdp, max_entries=single)
    assert len(whole.groups) == 1 and len(split.groups) > 1
    with pytest.raises(AgentError, match="one transition signature needs"):
        ExactSolver(mdp, max_entries=single - 1)
    monkeypatch.setattr(exact_factors, "_DP_BLOCKS", 0)
    greedy = ExactSolver(mdp)
    for steps in (1, 3, 5):
        expected = expected_q(flat, steps)
        for solver in (split, greedy):
            np.testing.assert_allclose(solver.value_table(steps), expected.max(axis=1), atol=1e-10)
            for s in (0, 7, len(flat.states) - 1):
                np.testing.assert_allclose(solver.q_values(flat.states[s], steps), expected[s], atol=1e-10)


@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1"])
def test_every_state_matches_dense_backward_induction_on_real_instances(name: str) -> None:
    """The factored contraction against the dense transition matrix on every state of two IPPC instances (1024 and
    512 states, 11 and 10 actions)."""
    from planner.rddl import catalog

    mdp = catalog.load(name)
    flat = flat_model(mdp)
    solver = ExactSolver(mdp)
    assert sorted(map(tuple, solver.space.states.tolist())) == sorted(map(tuple, flat.states.tolist()))
    order = [flat.index(state) for state in solver.space.states]
    for steps in (1, 4):
        np.testing.assert_allclose(solver.value_table(steps), expected_q(flat, steps).max(axis=1)[order], atol=1e-9)


def test_simulated_return_agrees_with_value() -> None:
    rng = np.random.default_rng(4)
    mdp = invariant_mdp(rng, horizon=6)
    agent = build_agent("exact", mdp)
    returns = np.array([run_episode(mdp, agent, seed).total for seed in range(400)])
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert se > 0
    assert abs(returns.mean() - optimal_value(mdp, mdp.init_state, mdp.horizon)) < 3.5 * se


def test_tables_are_cached_per_mdp_and_lookahead_truncates() -> None:
    rng = np.random.default_rng(5)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=8)
    first, second = ExactAgent(mdp), ExactAgent(mdp, lookahead=3)
    assert first.solver is second.solver
    flat = flat_model(mdp)
    first.act(mdp.init_state, 8)
    assert first.last.value == pytest.approx(expected_q(flat, 8)[flat.index(mdp.init_state)].max(), abs=1e-12)
    second.act(mdp.init_state, 8)
    assert second.last.value == pytest.approx(expected_q(flat, 3)[flat.index(mdp.init_state)].max(), abs=1e-12)
    second.act(mdp.init_state, 2)
    assert second.last.value == pytest.approx(expected_q(flat, 2)[flat.index(mdp.init_state)].max(), abs=1e-12)


def test_errors() -> None:
    rng = np.random.default_rng(6)
    big = random_factored_mdp(rng, cardinality=(2,) * 10, n_actions=2, max_parents=2)
    with pytest.raises(AgentError, match="has 1024 states, above max_states=100"):
        ExactAgent(big, max_states=100)
    mdp = invariant_mdp(rng)
    with pytest.raises(AgentError, match=r"has 54 states \(192 without the invariants\), above max_states=50"):
        build_agent("exact", mdp, max_states=50)
    with pytest.raises(AgentError, match="outside the states allowed by its invariants"):
        ExactAgent(invariant_mdp(rng, leaky=True))
    agent = ExactAgent(mdp)
    with pytest.raises(AgentError, match="violates the invariants of invariant on x0, x1, x2"):
        agent.act([1, 1, 0, 0, 0, 0, 0], 3)
    with pytest.raises(ValueError, match="non-integer values"):
        agent.act([0.5, 0, 1, 0, 0, 0, 0], 3)
    with pytest.raises(ValueError, match=r"expected \(7,\)"):
        agent.act([0, 1], 3)
    with pytest.raises(AgentError, match="max_states.*below the minimum"):
        build_agent("exact", mdp, max_states=0)
    with pytest.raises(ValueError, match="steps must be a non-negative integer"):
        optimal_value(mdp, mdp.init_state, -1)


def test_navigation_1_simulated_return_agrees_with_value() -> None:
    from planner.rddl import catalog

    mdp = catalog.load("navigation_inst_mdp__1")
    agent = build_agent("exact", mdp)
    assert agent.solver.space.size == 13
    returns = np.array([run_episode(mdp, agent, seed).total for seed in range(150)])
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - optimal_value(mdp, mdp.init_state, mdp.horizon)) < 3.5 * max(se, 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "elevators_inst_mdp__1"])
def test_real_instance_simulated_return_agrees_with_value(name: str) -> None:
    from planner.rddl import catalog

    mdp = catalog.load(name)
    agent = build_agent("exact", mdp)
    returns = np.array([run_episode(mdp, agent, seed).total for seed in range(100)])
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - optimal_value(mdp, mdp.init_state, mdp.horizon)) < 3.5 * max(se, 1e-9)
