"""VBP and MaxEnt VBP against dense brute-force recursions (tests/agents/mdps.py).

On a one-variable MDP the VBP factor graph is a tree (the reward R(x, a) is absorbed into the transition's region),
so its fixed point is exact: for a fixed eps the value of the chosen action is the eps-smoothed exponential-utility
Q-value and the action is its argmax; eps = 1 is the sum-product (marginal) value; eps -> 0 the best exponential
utility; MaxEnt mode the soft (MaxEnt) recursion. ``normalize=False`` keeps lambda (or alpha) in reward units.
"""

from __future__ import annotations

import dataclasses
import time
from itertools import pairwise

import numpy as np
import pytest

from planner.agents import AgentError, build_agent, vbp_kernels
from planner.agents.vbp import VBPAgent, eps_schedule
from planner.agents.vbp_graph import VBPGraph
from planner.mdp import FactoredMDP, Invariant, RewardTerm
from planner.simulator import run_episode
from tests.agents.mdps import (
    build_mdp,
    expected_q,
    exponential_q,
    flat_model,
    maxent_q,
    one_variable_mdp,
    random_factored_mdp,
    reactivity_mdp,
)

EXACT = {"normalize": False, "tol": 1e-10, "iterations": 400, "warm_start": False, "damping": 0.5}


def fixed_eps(eps: float, **extra: object) -> dict[str, object]:
    return {**EXACT, "min_eps": eps, "anneal": 0, **extra}


def lse(x: np.ndarray, tau: float) -> float:
    top = float(x.max())
    return top + tau * float(np.log(np.exp((x - top) / tau).sum()))


def duplicated_actions_mdp(rng: np.random.Generator, n_values: int = 3) -> FactoredMDP:
    """One variable; flat actions 1 and 2 are identical (one action class), so each class holds 1 or 2 actions."""
    n_actions = 4
    table = rng.dirichlet(np.full(n_values, 0.7), size=(n_values, n_actions))
    table[:, 2] = table[:, 1]
    reward = rng.normal(size=(n_values, n_actions))
    reward[:, 2] = reward[:, 1]
    return build_mdp("duplicated", [n_values], [(0,)], [table], [((0,), reward)], n_actions, [0], 6)


def shifted(mdp: FactoredMDP, constant: float) -> FactoredMDP:
    """The same MDP with ``constant`` added to R(s, a) (on its first reward term)."""
    first = mdp.rewards[0]
    terms = (RewardTerm(first.parents, first.action_class, first.table + constant),) + mdp.rewards[1:]
    return dataclasses.replace(mdp, rewards=terms)


# ------------------------------------------------------------------------------------------------ exactness
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("eps", [1.0, 0.3, 0.05])
def test_one_variable_fixed_eps_matches_smoothed_recursion(seed: int, eps: float) -> None:
    rng = np.random.default_rng(seed)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=6)
    flat, lam = flat_model(mdp), 0.4
    agent = VBPAgent(mdp, lookahead=5, lam=lam, **fixed_eps(eps))
    for state in range(4):
        action = agent.act([state], 6)
        q = exponential_q(flat, 5, lam, eps)[flat.index([state])]
        assert action == int(np.argmax(q))
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-7)
        assert agent.last.converged


def test_value_drops_the_smoothing_bonus_of_an_action_that_reaches_nothing() -> None:
    """With a state-only reward the last action affects nothing; the smoothed recursion still credits it
    eps log N_a, which the reported value leaves out."""
    rng = np.random.default_rng(12)
    table = rng.dirichlet(np.ones(3), size=(3, 4))
    reward = np.repeat(rng.normal(size=(3, 1)), 4, axis=1)
    mdp = build_mdp("state_reward", [3], [(0,)], [table], [((0,), reward)], 4, [1], 5)
    flat, lam, eps = flat_model(mdp), 0.5, 0.2
    agent = VBPAgent(mdp, lookahead=4, lam=lam, **fixed_eps(eps))
    action = agent.act(mdp.init_state, 5)
    q = exponential_q(flat, 4, lam, eps)[flat.index(mdp.init_state)]
    assert agent.last.value == pytest.approx((q[action] - eps * np.log(4)) / lam, abs=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_eps_one_is_the_marginal_value(seed: int) -> None:
    """eps = 1: (1/lam) log sum over actions and states of P exp(lam R), the sum-product value."""
    rng = np.random.default_rng(seed)
    mdp = one_variable_mdp(rng, n_values=3, n_actions=4, horizon=4)
    flat, lam = flat_model(mdp), 1.0
    agent = VBPAgent(mdp, lookahead=4, lam=lam, **fixed_eps(1.0))
    agent.act(mdp.init_state, 4)
    q = exponential_q(flat, 4, lam, 1.0)[flat.index(mdp.init_state)]
    # the chosen action's value minus log q(a) = the log partition function over every action sequence
    log_z = lse(q, 1.0)
    scores = agent.kernel.action_scores(agent._previous)
    log_q = scores - lse(scores, 1.0)
    assert agent.last.value - log_q[agent.last.action] / lam == pytest.approx(log_z / lam, abs=1e-7)


@pytest.mark.parametrize("seed", range(4))
def test_one_variable_eps_to_zero_is_best_exponential_utility(seed: int) -> None:
    rng = np.random.default_rng(seed + 10)
    mdp = one_variable_mdp(rng, n_values=5, n_actions=3, horizon=7)
    flat, lam = flat_model(mdp), 0.3
    agent = VBPAgent(mdp, lookahead=6, lam=lam, min_eps=1e-5, anneal=20, **{**EXACT})
    action = agent.act(mdp.init_state, 7)
    q = exponential_q(flat, 6, lam, 0.0)[flat.index(mdp.init_state)]
    assert action == int(np.argmax(q))
    assert agent.last.value == pytest.approx(q.max() / lam, abs=1e-3)


def test_flat_actions_sharing_a_class_count_in_the_smoothing() -> None:
    """The eps-smoothed max runs over flat actions, so a class of two actions weighs log 2 more."""
    rng = np.random.default_rng(3)
    mdp = duplicated_actions_mdp(rng)
    assert mdp.transitions[0].n_classes == 3
    flat, lam, eps = flat_model(mdp), 1.0, 0.5
    agent = VBPAgent(mdp, lookahead=4, lam=lam, **fixed_eps(eps))
    for state in range(3):
        action = agent.act([state], 4)
        q = exponential_q(flat, 4, lam, eps)[flat.index([state])]
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_small_lambda_tends_to_expected_reward_optimum(seed: int) -> None:
    rng = np.random.default_rng(seed + 20)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=6)
    flat = flat_model(mdp)
    s = flat.index(mdp.init_state)
    q_exp = expected_q(flat, 5)[s]
    values = []
    for lam in (0.1, 0.01):
        agent = VBPAgent(mdp, lookahead=5, lam=lam, min_eps=1e-4 * lam, anneal=20, **EXACT)
        agent.act(mdp.init_state, 6)
        values.append(agent.last.value)
        # the exact exponential utility of the same smoothing, for reference: VBP is exact on this tree
        q_lam = exponential_q(flat, 5, lam, 0.0)[s]
        assert agent.last.value == pytest.approx(q_lam.max() / lam, abs=1e-3)
    assert abs(values[1] - q_exp.max()) < abs(values[0] - q_exp.max()) + 1e-9
    assert abs(values[1] - q_exp.max()) < 0.05


@pytest.mark.parametrize("seed", range(3))
def test_deterministic_one_variable_returns_best_return(seed: int) -> None:
    rng = np.random.default_rng(seed + 30)
    mdp = one_variable_mdp(rng, n_values=5, n_actions=4, horizon=6, deterministic=True)
    flat = flat_model(mdp)
    q = expected_q(flat, 6)[flat.index(mdp.init_state)]
    for lam in (0.2, 2.0):
        agent = VBPAgent(mdp, lookahead=6, lam=lam, min_eps=1e-4, anneal=20, **EXACT)
        action = agent.act(mdp.init_state, 6)
        assert q[action] == pytest.approx(q.max(), abs=1e-9)
        assert agent.last.value == pytest.approx(q.max(), abs=2e-3)   # eps * log(N_a) per step, in reward units


@pytest.mark.parametrize("seed", range(3))
def test_deterministic_factored_mdp_solved_optimally(seed: int) -> None:
    """Deterministic dynamics from a known state: every belief is a point mass, the Bethe value is the return."""
    rng = np.random.default_rng(seed + 40)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, horizon=4, deterministic=True)
    flat = flat_model(mdp)
    q = expected_q(flat, 4)[flat.index(mdp.init_state)]
    agent = VBPAgent(mdp, lookahead=4, lam=0.5, min_eps=1e-3, anneal=20, **EXACT)
    action = agent.act(mdp.init_state, 4)
    assert q[action] == pytest.approx(q.max(), abs=1e-9)
    assert agent.last.value == pytest.approx(q.max(), abs=0.02)   # eps * log(N_a) per step, over lam


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("alpha", [1.0, 0.2])
def test_maxent_matches_soft_recursion(seed: int, alpha: float) -> None:
    rng = np.random.default_rng(seed + 50)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=6)
    flat = flat_model(mdp)
    agent = VBPAgent(mdp, mode="maxent", alpha=alpha, lookahead=5, **EXACT)
    for state in range(4):
        action = agent.act([state], 6)
        q = maxent_q(flat, 5, alpha)[flat.index([state])]
        assert action == int(np.argmax(q))
        assert agent.last.value == pytest.approx(q[action], abs=1e-7)


def test_maxent_counts_flat_actions_of_a_class() -> None:
    mdp = duplicated_actions_mdp(np.random.default_rng(4))
    flat = flat_model(mdp)
    agent = VBPAgent(mdp, mode="maxent", alpha=0.7, lookahead=4, **EXACT)
    agent.act(mdp.init_state, 4)
    q = maxent_q(flat, 4, 0.7)[flat.index(mdp.init_state)]
    assert agent.last.value == pytest.approx(q[agent.last.action], abs=1e-7)


# ------------------------------------------------------------------------------------------------ behaviour
def test_reactivity_mdp_collects_full_reward() -> None:
    """VBP plans for its own future reactions: it keeps the knob at 5 and reaches the goal at the end (1.0)."""
    mdp = reactivity_mdp()
    agent = build_agent("vbp", mdp)
    totals = [run_episode(mdp, agent, seed).total for seed in range(4)]
    assert totals == pytest.approx([1.0] * 4)


@pytest.mark.parametrize("mode", ["vbp", "maxent"])
def test_constant_reward_shift_changes_no_choice(mode: str) -> None:
    rng = np.random.default_rng(5)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, horizon=6)
    plain = VBPAgent(mdp, mode=mode, lookahead=4)
    moved = VBPAgent(shifted(mdp, 7.5), mode=mode, lookahead=4)
    for seed in range(3):
        a = run_episode(mdp, plain, seed)
        b = run_episode(shifted(mdp, 7.5), moved, seed)
        np.testing.assert_array_equal(a.actions, b.actions)
    state = mdp.init_state
    plain.reset(0)
    moved.reset(0)
    plain.act(state, 6)
    moved.act(state, 6)
    assert moved.last.value == pytest.approx(plain.last.value + 7.5 * 4, abs=1e-6)


@pytest.mark.parametrize("mode", ["vbp", "maxent"])
def test_seeded_runs_replay_identically(mode: str) -> None:
    rng = np.random.default_rng(6)
    mdp = random_factored_mdp(rng, cardinality=(3, 2, 2), n_actions=4, horizon=8)
    first = [run_episode(mdp, VBPAgent(mdp, mode=mode, lookahead=3), seed) for seed in (1, 2)]
    agent = VBPAgent(mdp, mode=mode, lookahead=3)
    second = [run_episode(mdp, agent, seed) for seed in (1, 2)]
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)


def test_warm_start_reaches_the_same_exact_decisions() -> None:
    rng = np.random.default_rng(7)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=8)
    flat, lam = flat_model(mdp), 0.5
    opts = {**fixed_eps(0.2), "warm_start": True}
    agent = VBPAgent(mdp, lookahead=4, lam=lam, **opts)
    agent.reset(0)
    for steps_left, state in zip((8, 7, 6, 5, 4, 3, 2, 1), (0, 1, 2, 3, 0, 1, 2, 3), strict=True):
        action = agent.act([state], steps_left)
        q = exponential_q(flat, min(4, steps_left), lam, 0.2)[flat.index([state])]
        assert action == int(np.argmax(q))
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-6)
    assert agent.last.extra["warm"]


@pytest.mark.parametrize("mode", ["vbp", "maxent"])
@pytest.mark.parametrize("max_signatures", [0, vbp_kernels.MAX_SIGNATURES])
def test_reused_work_arrays_change_no_decision(mode: str, max_signatures: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """One agent deciding with lookaheads that shrink and grow again (its kernel reuses its work arrays) decides
    exactly as a fresh agent per decision; ``max_signatures`` 0 gives every configuration its own signature."""
    monkeypatch.setattr(vbp_kernels, "MAX_SIGNATURES", max_signatures)
    rng = np.random.default_rng(10)
    mdp = random_factored_mdp(rng, cardinality=(3, 2, 2, 2), n_actions=4, max_parents=3, horizon=12)
    reused = VBPAgent(mdp, mode=mode, lookahead=5)
    for steps_left in (12, 2, 5, 3, 12, 1, 7):
        state = [int(rng.integers(c)) for c in mdp.cardinality]
        fresh = VBPAgent(mdp, mode=mode, lookahead=5)
        assert reused.act(state, steps_left) == fresh.act(state, steps_left)
        assert reused.last.value == fresh.last.value


def test_lookahead_one_picks_best_immediate_reward() -> None:
    rng = np.random.default_rng(8)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 3), n_actions=4, horizon=5)
    agent = VBPAgent(mdp, lookahead=1)
    action = agent.act(mdp.init_state, 5)
    rewards = np.array([mdp.reward(mdp.init_state, a) for a in range(mdp.n_actions)])
    assert rewards[action] == pytest.approx(rewards.max())


def test_past_deadline_returns_a_legal_action_after_one_iteration() -> None:
    rng = np.random.default_rng(9)
    mdp = random_factored_mdp(rng, horizon=6)
    agent = VBPAgent(mdp, lookahead=5, iterations=500, tol=0.0)
    action = agent._decide(mdp.init_state, 6, time.monotonic() - 1.0).action
    assert 0 <= action < mdp.n_actions
    assert agent.act(mdp.init_state, 6, deadline=time.monotonic() - 1.0) in range(mdp.n_actions)
    assert agent.last.iterations == 1


def test_eps_schedule_is_hyperbolic_and_floored() -> None:
    assert eps_schedule(0, 10, 0.01) == 1.0
    assert eps_schedule(10, 10, 0.01) == pytest.approx(0.01)
    assert eps_schedule(50, 10, 0.01) == pytest.approx(0.01)
    assert eps_schedule(3, 0, 0.05) == 0.05
    values = [eps_schedule(k, 10, 0.01) for k in range(12)]
    assert all(a >= b for a, b in pairwise(values))


@pytest.mark.parametrize(("kind", "kept"), [("exactly_one", [(0, 1, 0), (0, 1, 1), (1, 0, 0), (1, 0, 1)]),
                                             ("at_most_one", [(0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1),
                                                              (1, 0, 0), (1, 0, 1)])])
def test_invariants_restrict_parent_configurations(kind: str, kept: list[tuple[int, ...]]) -> None:
    rng = np.random.default_rng(11)
    tables = [rng.dirichlet(np.ones(2), size=(2, 2, 2, 3)) for _ in range(3)]
    mdp = build_mdp("inv", [2, 2, 2], [(0, 1, 2)] * 3, tables, [((0,), np.zeros((2, 3)))], 3, [1, 0, 0], 4,
                    invariants=(Invariant(kind, (0, 1)),))
    (group,) = [g for g in VBPGraph(mdp).groups if g.kind == "transition"]
    grid = np.array(np.unravel_index(group.configs[0], (2, 2, 2))).T
    assert [tuple(row) for row in grid] == kept
    np.testing.assert_array_equal(group.table[0], mdp.transitions[0].table.reshape(8, -1, 2)[group.configs[0]])
    (full,) = [g for g in VBPGraph(mdp, use_invariants=False).groups if g.kind == "transition"]
    assert full.n_configs == 8


# ------------------------------------------------------------------------------------------------ errors
def test_registered_and_bad_options_are_clear() -> None:
    mdp = one_variable_mdp(np.random.default_rng(0))
    assert isinstance(build_agent("vbp", mdp), VBPAgent)
    with pytest.raises(AgentError, match="option mode: 'fancy' is not one of vbp, maxent"):
        build_agent("vbp", mdp, mode="fancy")
    with pytest.raises(AgentError, match="option lam: 0.0 is below the minimum"):
        build_agent("vbp", mdp, lam=0.0)
    with pytest.raises(AgentError, match="option damping: 1.0 is above the maximum"):
        build_agent("vbp", mdp, damping=1.0)
    with pytest.raises(AgentError, match="iterations \\(2\\) must be at least inner_iterations \\(5\\)"):
        build_agent("vbp", mdp, iterations=2, inner_iterations=5)
    with pytest.raises(AgentError, match="unknown option"):
        build_agent("vbp", mdp, epsilon=0.1)
