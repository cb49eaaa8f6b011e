"""Agents on MDPs with intermediate variables: the exact agent composes them to the undecomposed dynamics, the
forward marginals propagate them within the slice, and an agent that does not support them refuses to be built."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.baselines import NoopAgent
from planner.agents.exact import ExactSolver
from planner.agents.marginals import ForwardModel
from planner.mdp import FactoredMDP
from planner.rddl import repository
from planner.simulator import run_episode
from tests.agents.intermediates import compose, or_tree_mdp
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit


def _assert_same_values(a: ExactSolver, b: ExactSolver, steps: int) -> None:
    assert a.space.size == b.space.size
    for k in range(steps + 1):
        assert np.allclose(a.value_table(k), b.value_table(k), rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_exact_on_intermediates_equals_exact_on_the_composed_mdp(seed: int) -> None:
    mdp = or_tree_mdp(np.random.default_rng(seed), k=5, horizon=5)
    _assert_same_values(ExactSolver(mdp), ExactSolver(compose(mdp)), mdp.horizon)
    state = np.array([1, 0, 0, 1, 0, 1])
    assert np.allclose(ExactSolver(mdp).q_values(state, 3), ExactSolver(compose(mdp)).q_values(state, 3))


@pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")
def test_exact_on_decomposed_tireworld_equals_exact_on_the_whole_one() -> None:
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    assert parts.n_intermediates and not whole.n_intermediates
    a, b = ExactSolver(parts), ExactSolver(whole)
    _assert_same_values(a, b, 8)
    assert np.allclose(a.q_values(parts.init_state, 8), b.q_values(whole.init_state, 8))


def test_exact_refuses_a_stochastic_intermediate() -> None:
    mdp = or_tree_mdp(np.random.default_rng(0), stochastic_root=True)
    with pytest.raises(AgentError, match="only deterministic intermediates"):
        build_agent("exact", mdp)


def test_an_agent_without_support_refuses_by_name() -> None:
    """Every shipped planner declares the support now; the contract's refusal, on a subclass that does not."""

    class Unsupported(NoopAgent):
        name = "unsupported"
        supports_intermediates = False

    with pytest.raises(AgentError, match="agent unsupported does not support intermediate variables"):
        Unsupported(or_tree_mdp(np.random.default_rng(0)))


@pytest.mark.parametrize("name", ["noop", "random", "exact", "arollout", "sogbofa", "vbp", "vilp", "csvi", "mfvi"])
def test_supporting_agents_play_an_episode(name: str) -> None:
    mdp = or_tree_mdp(np.random.default_rng(0), horizon=3)
    episode = run_episode(mdp, build_agent(name, mdp), seed=1)
    assert episode.actions.shape == (3,) and np.all(np.isfinite(episode.rewards))


def _independent_marginals(mdp: FactoredMDP, p: np.ndarray) -> np.ndarray:
    """Marginals (1, n + m, 2) with x_i true with probability ``p[i]`` (the intermediates' rows empty)."""
    mu = np.zeros((1, mdp.n_states + mdp.n_intermediates, 2))
    mu[0, :mdp.n_states, 1] = p
    mu[0, :mdp.n_states, 0] = 1 - p
    return mu


@pytest.mark.parametrize("k, block", [(5, 2), (7, 3)])
def test_forward_marginals_of_an_or_tree_are_exact_for_independent_inputs(k: int, block: int) -> None:
    rng = np.random.default_rng(k)
    mdp = or_tree_mdp(rng, k=k, block=block)
    model = ForwardModel(mdp)
    p = rng.uniform(0.05, 0.95, mdp.n_states)
    pi = rng.dirichlet(np.ones(mdp.n_actions))[None]
    mu = model.complete(_independent_marginals(mdp, p), pi)
    n = mdp.n_states
    for j, tr in enumerate(mdp.intermediates):   # every node: 1 - prod over the inputs below it of (1 - p)
        inputs = mdp.state_ancestors(tr.parents)
        assert mu[0, n + j, 1] == pytest.approx(1 - np.prod(1 - p[list(inputs)]), abs=1e-12)
    # the expectation of the reward and the next marginals equal those of the composed MDP's exact enumeration
    whole = compose(mdp)
    states = np.array(list(itertools.product((0, 1), repeat=n)))
    weight = np.prod(np.where(states == 1, p, 1 - p), axis=1)
    exact_r = sum(w * pi[0, a] * whole.reward(s, a) for s, w in zip(states, weight, strict=True)
                  for a in range(mdp.n_actions))
    assert model.expected_reward(_independent_marginals(mdp, p), pi)[0] == pytest.approx(exact_r, abs=1e-12)
    exact_next = sum(w * pi[0, a] * whole.next_distributions(s, a) for s, w in zip(states, weight, strict=True)
                     for a in range(mdp.n_actions))
    assert np.allclose(model.step(_independent_marginals(mdp, p), pi)[0, :n], exact_next, atol=1e-12)


def test_forward_gradient_through_intermediates_matches_finite_differences() -> None:
    mdp = or_tree_mdp(np.random.default_rng(4), k=5, horizon=4)
    model = ForwardModel(mdp)
    mu0 = model.point_marginals(np.array([0, 1, 0, 0, 0, 1]))
    pis = np.random.default_rng(5).dirichlet(np.ones(mdp.n_actions), size=(3, 2))           # (K, B, N_a)
    values, grads = model.value_and_grad(mu0, pis)
    assert np.allclose(values, model.rollout(mu0, list(pis)), atol=1e-12)
    eps = 1e-6
    for t, b, a in [(0, 0, 0), (0, 1, 3), (1, 0, 2), (2, 1, 5)]:
        plus, minus = pis.copy(), pis.copy()
        plus[t, b, a] += eps
        minus[t, b, a] -= eps
        numeric = (model.rollout(mu0, list(plus))[b] - model.rollout(mu0, list(minus))[b]) / (2 * eps)
        assert grads[t, b, a] == pytest.approx(numeric, abs=1e-6)


def test_intermediate_ancestors_are_the_intermediates_below_a_node() -> None:
    """On an OR tree the root reads every intermediate (the tree's nodes), a block node only itself, and a state
    variable none."""
    mdp = or_tree_mdp(np.random.default_rng(0), k=7, block=2)
    n, m = mdp.n_states, mdp.n_intermediates
    root = n + m - 1
    assert mdp.intermediate_ancestors((root,)) == set(range(n, n + m))
    assert mdp.intermediate_ancestors((0, n)) == {n}
    assert mdp.intermediate_ancestors((0, 1)) == set()
