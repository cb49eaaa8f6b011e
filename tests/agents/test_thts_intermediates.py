"""THTS on MDPs with intermediate variables: its determinization, reward locks and search equal those of the same MDP
with the intermediates folded in (``tests.agents.intermediates.compose``), and it converges to the exact optimum."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.determinization import Determinization
from planner.agents.exact import ExactSolver
from planner.agents.reward_lock import RewardLockDetector
from planner.agents.thts import THTSAgent
from planner.mdp import FactoredMDP, RewardTerm, Transition
from planner.rddl import repository
from planner.simulator import run_episode
from tests.agents.intermediates import compose, or_tree_mdp, side_by_side
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit


def _action_dependent(mdp: FactoredMDP) -> FactoredMDP:
    """``mdp`` (an ``or_tree_mdp``) whose first intermediate also reads the action: ``set(0)`` makes it true, so
    every intermediate above it depends on the action through it."""
    first = mdp.intermediates[0]
    classes = np.zeros(mdp.n_actions, dtype=np.int32)
    classes[1] = 1
    forced = np.zeros_like(first.table[..., 0, :])
    forced[..., 1] = 1.0
    table = np.stack([first.table[..., 0, :], forced], axis=-2)
    return dataclasses.replace(mdp, intermediates=(Transition(first.parents, classes, table),
                                                   *mdp.intermediates[1:])).validate()


def _most_likely(mdp: FactoredMDP) -> FactoredMDP:
    """``mdp`` with every intermediate's rows replaced by the one-hot row of its likeliest value (ties: lowest)."""
    tables = []
    for tr in mdp.intermediates:
        one_hot = np.eye(tr.table.shape[-1])[tr.table.argmax(axis=-1)]
        tables.append(Transition(tr.parents, tr.action_class, one_hot))
    return dataclasses.replace(mdp, intermediates=tuple(tables),
                               intermediate_kinds=("decomposition",) * mdp.n_intermediates).validate()


def _all_states(mdp: FactoredMDP) -> np.ndarray:
    return np.array(list(itertools.product(*[range(int(c)) for c in mdp.cardinality])), dtype=np.uint8)


def _assert_same_determinization(mdp: FactoredMDP, folded: FactoredMDP, states: np.ndarray, depth: int) -> None:
    a, b = Determinization(mdp), Determinization(folded)
    ea, eb = a.expand(states), b.expand(states)
    np.testing.assert_allclose(ea.rewards, eb.rewards, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.successors(ea), b.successors(eb))
    np.testing.assert_allclose(a.search(states, depth).q, b.search(states, depth).q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.values(states, depth), b.values(states, depth), rtol=0, atol=1e-9)


@pytest.mark.parametrize("dependent", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_determinization_equals_that_of_the_composed_mdp(seed: int, dependent: bool) -> None:
    mdp = or_tree_mdp(np.random.default_rng(seed), k=5, horizon=5)
    mdp = _action_dependent(mdp) if dependent else mdp
    _assert_same_determinization(mdp, compose(mdp), _all_states(mdp), 4)


def test_determinization_takes_the_likeliest_value_of_a_stochastic_intermediate() -> None:
    mdp = _action_dependent(or_tree_mdp(np.random.default_rng(2), k=5, horizon=5, stochastic_root=True))
    assert "interm" in mdp.intermediate_kinds
    _assert_same_determinization(mdp, compose(_most_likely(mdp)), _all_states(mdp), 3)


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_determinization_of_decomposed_tireworld_equals_that_of_the_whole_one() -> None:
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    assert parts.n_intermediates and not whole.n_intermediates
    rng = np.random.default_rng(0)
    states = np.vstack([np.asarray(whole.init_state, dtype=np.uint8)[None],
                        np.stack([run_episode(whole, build_agent("random", whole, seed=e), e).states
                                  for e in range(3)]).reshape(-1, whole.n_states).astype(np.uint8)])
    states = states[rng.permutation(len(states))[:40]]
    _assert_same_determinization(parts, whole, states, 4)


def _lock_mdp() -> FactoredMDP:
    """An ``or_tree_mdp`` whose inputs stay true once set and whose z' is the root (their OR): exactly the states
    with z and some input true are reward locks (reward 3 per step: the root's 1 and z's 2, no action cost)."""
    mdp = or_tree_mdp(np.random.default_rng(0), k=4, horizon=5)
    k, n_a = mdp.n_states - 1, mdp.n_actions
    transitions = []
    for i in range(k):
        cls = np.zeros(n_a, dtype=np.int32)
        cls[i + 1] = 1
        p = np.array([[0.3, 1.0], [1.0, 1.0]])                                   # (x_i, class): absorbing at 1
        transitions.append(Transition((i,), cls, np.stack([1 - p, p], axis=-1)))
    root = mdp.transitions[k].parents[1]
    transitions.append(Transition((root,), np.zeros(n_a, dtype=np.int32), np.eye(2)[:, None, :]))
    return dataclasses.replace(mdp, transitions=tuple(transitions), rewards=mdp.rewards[:2]).validate()


def test_reward_locks_equal_those_of_the_composed_mdp() -> None:
    mdp = _lock_mdp()
    states = _all_states(mdp)
    ours, folded = RewardLockDetector(mdp).lock_rewards(states), RewardLockDetector(compose(mdp)).lock_rewards(states)
    np.testing.assert_array_equal(ours, folded)
    expected = (states[:, -1] == 1) & states[:, :-1].any(axis=1)
    np.testing.assert_array_equal(~np.isnan(ours), expected)
    assert np.all(ours[expected] == 3.0)


def test_reward_locks_are_not_invented_through_intermediates() -> None:
    # the lock MDP with a reward term on the first intermediate that pays only under set(0): never constant
    mdp = _lock_mdp()
    extra = RewardTerm((mdp.n_states,), (np.arange(mdp.n_actions) == 1).astype(np.int32),
                       np.array([[0.0, 0.0], [0.0, 1.0]]), "y0 and set0")
    mdp = dataclasses.replace(mdp, rewards=(*mdp.rewards, extra)).validate()
    assert np.all(np.isnan(RewardLockDetector(mdp).lock_rewards(_all_states(mdp))))


@pytest.mark.parametrize("heuristic", ["determinized", "rollout"])
@pytest.mark.parametrize("seed", [0, 1])
def test_thts_converges_to_the_exact_optimum_on_intermediates(seed: int, heuristic: str) -> None:
    mdp = _action_dependent(or_tree_mdp(np.random.default_rng(seed), k=4, horizon=4))
    steps, state = mdp.horizon, np.asarray(mdp.init_state)
    exact = ExactSolver(compose(mdp)).q_values(state, steps)
    errors = []
    for budget in (1, 30, 3000):  # every next state enumerated (at most 2^5): solved after a few hundred trials
        agent = THTSAgent(mdp, trials=budget, seconds=0, seed=seed, heuristic=heuristic, enumerate_outcomes=32)
        agent.reset(0)
        action = agent.act(state, steps)
        errors.append(float(np.abs(_root_q(agent, state, steps) - exact).max()))
    assert agent._graph[steps][state.astype(agent.dtype).tobytes()].solved and errors[-1] < 1e-9
    assert exact[action] == pytest.approx(exact.max(), abs=1e-9)
    assert errors[0] > errors[-1]


def _root_q(agent: THTSAgent, state: np.ndarray, steps: int) -> np.ndarray:
    """Q (N_a,) of every flat action at the root of the last decision."""
    root = agent._graph[steps][np.asarray(state, dtype=agent.dtype).tobytes()]
    info = root.info
    return np.asarray(root.q)[info.rep_index] - info.rewards[info.rep_of] + info.rewards


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_thts_converges_to_the_exact_optimum_on_decomposed_tireworld() -> None:
    parts = compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    steps, state = 6, np.asarray(parts.init_state)
    exact = ExactSolver(parts).q_values(state, steps)
    errors = []
    for budget in (1, 100, 5000):
        agent = THTSAgent(parts, trials=budget, seconds=0, seed=0, heuristic="determinized")
        agent.reset(0)
        action = agent.act(state, steps)
        errors.append(float(np.abs(_root_q(agent, state, steps) - exact).max()))
    assert errors[-1] < 1e-9 and errors[0] > errors[-1]
    assert exact[action] == pytest.approx(exact.max(), abs=1e-9)


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
@pytest.mark.parametrize("preset", [None, "competition"])
def test_thts_on_decomposed_tireworld_plays_as_on_the_whole_one(preset: str | None) -> None:
    # same heuristic depth, values, representatives, locks and draws: the same seeded episode, decision by decision
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    options = {"trials": 100, "seconds": 0.0, **({"preset": preset} if preset else {})}
    a, b = THTSAgent(whole, **options), THTSAgent(parts, **options)
    assert a.depth == b.depth
    for ours, theirs in side_by_side(whole, a, b):
        assert theirs.value == pytest.approx(ours.value, abs=1e-9)


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_rollout_heuristic_on_decomposed_tireworld_equals_that_of_the_whole_one() -> None:
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    states = np.stack(run_episode(whole, build_agent("random", whole, seed=0), 0).states[:10]).astype(np.uint8)
    a, b = (THTSAgent(mdp, trials=1, seconds=0.0, heuristic="rollout") for mdp in (whole, parts))
    q_whole, q_parts = a._rollout_q(a.det.expand(states), 5), b._rollout_q(b.det.expand(states), 5)
    # the product rule treats the blocks of an OR under the uniform action mixture as independent (README)
    np.testing.assert_allclose(q_parts, q_whole, rtol=0, atol=1e-6)


@pytest.mark.parametrize("preset", [None, "competition"])
def test_seeded_episodes_replay_identically(preset: str | None) -> None:
    mdp = _action_dependent(or_tree_mdp(np.random.default_rng(3), k=5, horizon=6))
    options = {"trials": 200, "seconds": 0.0, **({"preset": preset} if preset else {})}
    first, second = (run_episode(mdp, build_agent("thts", mdp, **options), seed=4) for _ in range(2))
    np.testing.assert_array_equal(first.actions, second.actions)
    np.testing.assert_array_equal(first.rewards, second.rewards)
    np.testing.assert_array_equal(first.states, second.states)


def test_thts_refuses_a_stochastic_intermediate() -> None:
    mdp = or_tree_mdp(np.random.default_rng(0), stochastic_root=True)
    with pytest.raises(AgentError, match="only deterministic intermediates"):
        build_agent("thts", mdp, trials=10, seconds=0)
