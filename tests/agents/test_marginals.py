"""The product-approximation forward pass against a brute-force loop, exact cases, and its reverse pass."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import planner.agents.marginals as marginals
from planner.agents.marginals import ForwardModel, _contract, _flat_marginals, _mixed, project_simplex
from planner.mdp import FactoredMDP
from tests.agents.mdps import flat_model, one_variable_mdp, random_factored_mdp, random_rollout_q


def brute_step(mdp: FactoredMDP, mu: list[np.ndarray], pi: np.ndarray) -> list[np.ndarray]:
    """One product-approximation step by explicit enumeration of every parent configuration and flat action."""
    out = []
    for tr, card in zip(mdp.transitions, mdp.cardinality, strict=True):
        nxt = np.zeros(int(card))
        for config in itertools.product(*[range(int(mdp.cardinality[p])) for p in tr.parents]):
            weight = np.prod([mu[p][x] for p, x in zip(tr.parents, config, strict=True)])
            for a in range(mdp.n_actions):
                nxt += weight * pi[a] * tr.table[config + (tr.action_class[a],)]
        out.append(nxt)
    return out


def brute_reward(mdp: FactoredMDP, mu: list[np.ndarray], pi: np.ndarray) -> float:
    total = 0.0
    for term in mdp.rewards:
        for config in itertools.product(*[range(int(mdp.cardinality[p])) for p in term.parents]):
            weight = np.prod([mu[p][x] for p, x in zip(term.parents, config, strict=True)])
            for a in range(mdp.n_actions):
                total += weight * pi[a] * term.table[config + (term.action_class[a],)]
    return total


def brute_rollout(mdp: FactoredMDP, state: np.ndarray, pis: list[np.ndarray]) -> float:
    mu = [np.eye(int(c))[int(x)] for c, x in zip(mdp.cardinality, state, strict=True)]
    value = 0.0
    for pi in pis:
        value += brute_reward(mdp, mu, pi)
        mu = brute_step(mdp, mu, pi)
    return value


def as_list(mdp: FactoredMDP, mu: np.ndarray) -> list[np.ndarray]:
    return [mu[i, :int(c)] for i, c in enumerate(mdp.cardinality)]


@pytest.mark.parametrize("seed", range(4))
def test_step_and_reward_match_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 4), n_actions=4, max_parents=3)
    model = ForwardModel(mdp)
    mu_list = [rng.dirichlet(np.ones(int(c))) for c in mdp.cardinality]
    mu = np.zeros((1, mdp.n_states, model.n_values))
    for i, m in enumerate(mu_list):
        mu[0, i, :len(m)] = m
    pis = rng.dirichlet(np.ones(mdp.n_actions), size=3)
    nxt = model.step(mu, pis)
    rewards = model.expected_reward(mu, pis)
    for b in range(3):
        expected = brute_step(mdp, mu_list, pis[b])
        for i, e in enumerate(expected):
            np.testing.assert_allclose(nxt[b, i, :len(e)], e, atol=1e-12)
            assert np.all(nxt[b, i, len(e):] == 0)
        assert rewards[b] == pytest.approx(brute_reward(mdp, mu_list, pis[b]), abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_rollout_matches_brute_force_with_batches(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    mdp = random_factored_mdp(rng, cardinality=(3, 2, 2), n_actions=3, max_parents=3, horizon=5)
    model = ForwardModel(mdp)
    pis = rng.dirichlet(np.ones(mdp.n_actions), size=(4, 2))
    values = model.rollout(model.point_marginals(mdp.init_state), list(pis))
    tape_values, _ = model.value_and_grad(model.point_marginals(mdp.init_state), pis)
    for b in range(2):
        expected = brute_rollout(mdp, mdp.init_state, list(pis[:, b]))
        assert values[b] == pytest.approx(expected, abs=1e-10)
        assert tape_values[b] == pytest.approx(expected, abs=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_one_variable_rollout_is_exact(seed: int) -> None:
    rng = np.random.default_rng(20 + seed)
    mdp = one_variable_mdp(rng, n_values=5, n_actions=4, horizon=6)
    model = ForwardModel(mdp)
    flat = flat_model(mdp)
    for steps in (1, 3, 6):
        q = random_rollout_q(flat, steps)[flat.index(mdp.init_state)]
        first = np.eye(mdp.n_actions)
        pis = [first] + [model.uniform_policy()] * (steps - 1)
        np.testing.assert_allclose(model.rollout(model.point_marginals(mdp.init_state), pis), q, atol=1e-10)


def numeric_gradient(model: ForwardModel, mu0: np.ndarray, pis: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central finite differences (K, B, N_a) of each batch element's rollout value w.r.t. its plan ``pis``."""
    numeric = np.zeros_like(pis)
    for idx in np.ndindex(*pis.shape):
        plus, minus = pis.copy(), pis.copy()
        plus[idx] += h
        minus[idx] -= h
        numeric[idx] = (model.rollout(mu0, list(plus))[idx[1]] - model.rollout(mu0, list(minus))[idx[1]]) / (2 * h)
    return numeric


@pytest.mark.parametrize("seed", range(4))
def test_gradient_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(30 + seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=3, horizon=4)
    model = ForwardModel(mdp)
    mu0 = model.point_marginals(mdp.init_state)
    pis = rng.dirichlet(np.ones(mdp.n_actions), size=(4, 2))
    _, grad = model.value_and_grad(mu0, pis)
    np.testing.assert_allclose(grad, numeric_gradient(model, mu0, pis), atol=1e-6)
    assert np.abs(grad).max() > 1e-3


def test_split_contractions_match_brute_force_and_finite_differences() -> None:
    """Factors with up to six parents of mixed cardinalities: the table is contracted with the joint of the first
    parents and then with the joint of the others (both sides with several parents), forward and reverse."""
    rng = np.random.default_rng(50)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2, 3, 2), n_actions=3, max_parents=6, horizon=3)
    model = ForwardModel(mdp)
    assert any(0 < g.split < len(g.parent_cards) - 1 and g.split > 1 for g in model.transition_groups)
    mu0 = model.point_marginals(mdp.init_state)
    pis = rng.dirichlet(np.ones(mdp.n_actions), size=(3, 2))
    values, grad = model.value_and_grad(mu0, pis)
    for b in range(2):
        assert values[b] == pytest.approx(brute_rollout(mdp, mdp.init_state, list(pis[:, b])), abs=1e-10)
    np.testing.assert_allclose(grad, numeric_gradient(model, mu0, pis), atol=1e-6)


def test_shared_action_distribution_is_premixed_per_distribution() -> None:
    """A batch-1 action distribution is mixed into the tables (kept per distribution, at most ``_PREMIXED_KEPT``):
    the same next marginals and rewards as the per-batch path, also when the distribution changes between calls and
    after the kept tables were dropped."""
    rng = np.random.default_rng(60)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 4), n_actions=4, max_parents=3)
    model = ForwardModel(mdp)
    mu = np.zeros((3, mdp.n_states, model.n_values))
    for i, c in enumerate(mdp.cardinality):
        mu[:, i, :c] = rng.dirichlet(np.ones(int(c)), size=3)
    first, second = rng.dirichlet(np.ones(mdp.n_actions), size=(2, 1))
    many = list(rng.dirichlet(np.ones(mdp.n_actions), size=(marginals._PREMIXED_KEPT + 1, 1)))
    for pi in (first, second, first, *many, first):
        assert len(model._premixed) <= marginals._PREMIXED_KEPT
        batched = np.repeat(pi, 3, axis=0)
        np.testing.assert_allclose(model.step(mu, pi), model.step(mu, batched), atol=1e-14)
        np.testing.assert_allclose(model.expected_reward(mu, pi), model.expected_reward(mu, batched), atol=1e-14)


def test_tapeless_contraction_is_the_taped_one_exactly() -> None:
    """``_mixed`` (the forward passes without a tape) gives bit for bit the ``mixed`` of ``_contract``, for groups
    with no, one and several parents on either side of the split, from marginals laid out either way; and a step
    from its own (transposed-layout) result equals a step from a C-ordered copy of it."""
    rng = np.random.default_rng(70)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2, 3, 2), n_actions=3, max_parents=6, horizon=3)
    model = ForwardModel(mdp)
    sides = {(g.gather[0].shape[0], g.gather[1].shape[0]) for g in model.transition_groups + model.reward_groups}
    assert {m for m, _ in sides} >= {0, 1} and any(m > 1 for m, _ in sides)
    assert any(r == 0 for _, r in sides) and any(r > 1 for _, r in sides)
    mu = np.zeros((5, mdp.n_states, model.n_values))
    for i, c in enumerate(mdp.cardinality):
        mu[:, i, :c] = rng.dirichlet(np.ones(int(c)), size=5)
    pi = rng.dirichlet(np.ones(mdp.n_actions), size=(1,))
    transitions, rewards, _ = model.premixed_tables(pi)
    for flat in (_flat_marginals(mu), np.ascontiguousarray(_flat_marginals(mu))):
        for group, table in zip(model.transition_groups + model.reward_groups, transitions + rewards, strict=True):
            for tab in (table, group.table):
                assert np.array_equal(_mixed(group, flat, tab), _contract(group, flat, tab).mixed)
    nxt = model.step(mu, pi)
    assert np.array_equal(model.step(nxt, pi), model.step(np.ascontiguousarray(nxt), pi))


def test_project_simplex() -> None:
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 6)) * 2
    p = project_simplex(x)
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-12)
    assert np.all(p >= 0)
    # The projection is the closest point: no random simplex point is closer.
    others = rng.dirichlet(np.ones(6), size=(50, 200))
    assert np.all(((p - x) ** 2).sum(-1) <= ((others - x[:, None]) ** 2).sum(-1).min(-1) + 1e-12)
    q = rng.dirichlet(np.ones(6), size=10)
    np.testing.assert_allclose(project_simplex(q), q, atol=1e-12)
