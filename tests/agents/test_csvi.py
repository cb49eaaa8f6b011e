"""CSVI-Bwd: the collapsed likelihood against the flat state space, the collapsed bound against a dense reference,
coordinate ascent (monotone with the exact expectation, the fixed point against a brute-force optimization, the
closed form for one decision), EM rounds, the Monte Carlo expectation, and CSVI's bound against MFVI's."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import logsumexp, softmax

from planner.agents.csvi import CSVIAgent
from planner.agents.evidence import em_prior
from planner.agents.mfvi import MFVIAgent
from planner.mdp import FactoredMDP
from tests.agents import evidence_oracle as oracle
from tests.agents.mdps import independent_mdp, one_variable_mdp, random_factored_mdp

EXACT = {"samples": 10**6}          # every joint value of the other decisions, weighted by q


def uniform_prior(steps: int, n_actions: int) -> np.ndarray:
    return np.full((steps, n_actions), -np.log(n_actions))


def exact_cases() -> list[FactoredMDP]:
    """MDPs on which the product-approximation forward pass is exact."""
    rng = np.random.default_rng(11)
    return [one_variable_mdp(rng, n_values=3, n_actions=2, horizon=4),
            one_variable_mdp(rng, n_values=2, n_actions=3, horizon=4),
            independent_mdp(rng, (2, 3), 2, 4)]


def coordinate_ascent(agent: CSVIAgent, state: np.ndarray, log_prior: np.ndarray, sweeps: int) -> list[float]:
    """The bound after every single-decision update of ``sweeps`` sweeps (the agent's update, step by step)."""
    q = np.exp(log_prior)
    bounds = [agent.elbo(state, q, log_prior)]
    for _ in range(sweeps):
        for t in range(q.shape[0]):
            q[t] = softmax(log_prior[t] + agent.expected_log_likelihood(state, q, t))
            bounds.append(agent.elbo(state, q, log_prior))
    return bounds


@pytest.mark.parametrize("case", range(3))
@pytest.mark.parametrize("steps", [1, 2, 3])
def test_likelihood_is_the_exact_mean_evidence(case: int, steps: int) -> None:
    mdp = exact_cases()[case]
    agent = CSVIAgent(mdp)
    truth = oracle.exact_likelihoods(agent.evidence, mdp.init_state, steps)
    plans = np.array(list(truth), dtype=np.int64).T
    np.testing.assert_allclose(agent.likelihood(mdp.init_state, plans), list(truth.values()), rtol=1e-12)


@pytest.mark.parametrize("case", range(3))
def test_bound_matches_the_dense_reference(case: int) -> None:
    mdp = exact_cases()[case]
    agent = CSVIAgent(mdp, **EXACT)
    truth = oracle.exact_likelihoods(agent.evidence, mdp.init_state, 3)
    rng = np.random.default_rng(case)
    for _ in range(3):
        q = rng.dirichlet(np.ones(mdp.n_actions), size=3)
        prior = np.log(rng.dirichlet(np.ones(mdp.n_actions), size=3))
        assert agent.elbo(mdp.init_state, q, prior) == pytest.approx(oracle.collapsed_elbo(truth, q, prior), rel=1e-12)


@pytest.mark.parametrize("case", range(3))
def test_bound_never_decreases_with_the_exact_expectation(case: int) -> None:
    mdp = exact_cases()[case]
    agent = CSVIAgent(mdp, **EXACT)
    bounds = coordinate_ascent(agent, mdp.init_state, uniform_prior(4, mdp.n_actions), 6)
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(bounds))


@pytest.mark.parametrize("seed", range(3))
def test_one_decision_is_the_exact_posterior(seed: int) -> None:
    """K = 1: q(a) ~ pi(a) P(O = 1 | a) and the bound is log sum_a pi(a) P(O = 1 | a), the log evidence."""
    mdp = random_factored_mdp(np.random.default_rng(seed), n_actions=4, horizon=3)
    agent = CSVIAgent(mdp, tol=0.0)
    likelihood = agent.likelihood(mdp.init_state, np.arange(4)[None, :])
    agent.act(mdp.init_state, 1)
    assert agent.last.value == pytest.approx(np.log(likelihood.mean()), abs=1e-12)
    assert agent.last.extra["q_first"] == pytest.approx(likelihood.max() / likelihood.sum(), abs=1e-12)


@pytest.mark.parametrize("case", range(4))
def test_fixed_point_maximizes_its_bound(case: int) -> None:
    """Against a brute-force search over every product q(a) (softmax logits, quasi-Newton, 6 random starts) of
    the same bound: the agent's own likelihoods, exact on the first three MDPs, the product approximation on the
    two-entity MDP with cross-dependencies."""
    mdp = (exact_cases() + [random_factored_mdp(np.random.default_rng(4), cardinality=(2, 3), n_actions=2)])[case]
    steps, n_a = 3, mdp.n_actions
    agent = CSVIAgent(mdp, tol=1e-12, iterations=500, **EXACT)
    plans = np.array(list(itertools.product(range(n_a), repeat=steps)), dtype=np.int64)
    likelihoods = dict(zip(map(tuple, plans), agent.likelihood(mdp.init_state, plans.T), strict=True))
    prior = uniform_prior(steps, n_a)
    result = agent.infer(mdp.init_state, steps, prior, None)
    assert result.converged
    assert result.elbo == pytest.approx(oracle.collapsed_elbo(likelihoods, result.q, prior), abs=1e-12)

    def negative(x: np.ndarray) -> float:
        return -oracle.collapsed_elbo(likelihoods, softmax(x.reshape(steps, n_a), axis=1), prior)

    rng = np.random.default_rng(case)
    best = max(-minimize(negative, rng.normal(scale=3.0, size=steps * n_a), method="L-BFGS-B").fun
               for _ in range(6))
    assert result.elbo >= best - 1e-7


def test_em_rounds_never_lower_the_bound() -> None:
    """Each EM round starts from the previous posterior as its prior, so with the exact expectation the bound of
    round k+1 is at least E_q[log P(O | a)] of round k, itself at least round k's bound."""
    mdp = one_variable_mdp(np.random.default_rng(5), n_values=3, n_actions=3, horizon=4)
    agent = CSVIAgent(mdp, tol=1e-12, iterations=200, **EXACT)
    prior = uniform_prior(3, 3)
    bounds = []
    for _ in range(4):
        result = agent.infer(mdp.init_state, 3, prior, None)
        bounds.append(result.elbo)
        prior = em_prior(result.q)
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(bounds))
    assert bounds[-1] > bounds[0]


def test_sampled_expectation_approaches_the_exact_one() -> None:
    mdp = random_factored_mdp(np.random.default_rng(6), n_actions=3, horizon=5)
    q = np.random.default_rng(0).dirichlet(np.ones(3), size=4)
    exact = CSVIAgent(mdp, **EXACT).expected_log_likelihood(mdp.init_state, q, 1)
    sampled = CSVIAgent(mdp, samples=4000).expected_log_likelihood(mdp.init_state, q, 1)
    np.testing.assert_allclose(sampled, exact, atol=2e-3)


# ------------------------------------------------------------------------------------------ CSVI against MFVI
@pytest.mark.parametrize("case", range(3))
def test_collapsed_bound_is_at_least_the_mean_field_bound(case: int) -> None:
    """For MFVI's own q(a), the collapsed bound of the same (softened-chain) model is above MFVI's bound: summing the
    states and reward variables out exactly can only tighten it. The CSVI agent's model averages the rewards exactly
    instead of through softened gates; the two likelihoods differ by O(soften), and the agent's fixed point is above
    MFVI's too."""
    mdp = exact_cases()[case]
    steps = 3
    prior = uniform_prior(steps, mdp.n_actions)
    mfvi = MFVIAgent(mdp, tol=1e-10, iterations=2000)
    mean_field = mfvi.infer(mdp.init_state, steps, prior, None)
    softened = oracle.exact_likelihoods(mfvi.evidence, mdp.init_state, steps, chain_softened=True)
    assert oracle.collapsed_elbo(softened, mean_field.q, prior) >= mean_field.elbo
    csvi = CSVIAgent(mdp, tol=1e-10, iterations=200, **EXACT)
    collapsed = csvi.infer(mdp.init_state, steps, prior, None)
    assert collapsed.elbo >= mean_field.elbo
    averaged = oracle.exact_likelihoods(csvi.evidence, mdp.init_state, steps)
    # each of the K (N_r + 1) gates moves P(O = 1) by at most soften
    slack = steps * (csvi.evidence.n_terms + 1) * csvi.evidence.soften
    for seq, p in averaged.items():
        assert abs(np.log(p) - np.log(softened[seq])) <= slack / (min(p, softened[seq]) - slack)
    # and both are bounds of the log evidence of the (exactly averaged) model
    log_evidence = logsumexp(np.log(list(averaged.values()))) - steps * np.log(mdp.n_actions)
    assert collapsed.elbo <= log_evidence + 1e-12
