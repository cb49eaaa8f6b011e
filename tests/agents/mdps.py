"""Test MDPs and dense brute-force references for the planner tests.

Builders return ``FactoredMDP`` instances (multi-valued variables allowed); the references enumerate the flat
state space (product of the cardinalities), so keep the MDPs small (a few hundred joint states at most).

References, for a lookahead of ``steps`` decisions and objective sum_{t<steps} R(s_t, a_t) (no terminal value):

* ``expected_q``: Q*_0(s, a) of expected-reward backward induction, shape (S, N_a).
* ``exponential_q(lam, eps)``: log-space recursion Q_t(s,a) = lam R(s,a) + log sum_s' P(s'|s,a) exp W_{t+1}(s'),
  W_t = max_a Q_t (eps = 0) or eps * logsumexp_a(Q_t / eps); the best exponential utility is W_0 / lam.
  eps = 1 is the sum-product (marginal) value.
* ``maxent_q(alpha)``: additive soft recursion Q_t = R + P W_{t+1}, W_t = alpha * logsumexp_a(Q_t / alpha).
* ``random_rollout_q``: value of "first action a, then uniformly random legal actions".
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from planner.mdp import FactoredMDP

# re-exported for the tests: the constructions and the reactivity MDP live with the paper's experiments
from planner.paper.reactivity import REACTIVITY_T, reactivity_mdp  # noqa: F401
from planner.paper.tables import FlatModel, build_mdp, compress_actions, flat_model, single_fluent_actions  # noqa: F401


def _random_distributions(rng: np.random.Generator, shape: tuple[int, ...], card: int,
                          deterministic: bool) -> np.ndarray:
    if deterministic:
        choice = rng.integers(card, size=shape)
        return np.eye(card)[choice]
    probs = rng.dirichlet(np.full(card, 0.7), size=shape)
    return probs


def one_variable_mdp(rng: np.random.Generator, n_values: int = 4, n_actions: int = 3, horizon: int = 5,
                     deterministic: bool = False) -> FactoredMDP:
    """One variable with itself as parent, stochastic (or deterministic) dynamics and a reward R(x, a)."""
    table = _random_distributions(rng, (n_values, n_actions), n_values, deterministic)
    reward = rng.normal(size=(n_values, n_actions))
    return build_mdp("one_variable", [n_values], [(0,)], [table], [((0,), reward)], n_actions,
                     [int(rng.integers(n_values))], horizon)


def independent_mdp(rng: np.random.Generator, cardinality: tuple[int, ...], n_actions: int,
                    horizon: int) -> FactoredMDP:
    """Variables that read only themselves (sharing the action), single-variable rewards R_i(x_i, a)."""
    tables = [rng.dirichlet(np.full(c, 0.7), size=(c, n_actions)) for c in cardinality]
    rewards = [((i,), rng.normal(size=(c, n_actions))) for i, c in enumerate(cardinality)]
    init = [int(rng.integers(c)) for c in cardinality]
    return build_mdp("independent", list(cardinality), [(i,) for i in range(len(cardinality))], tables, rewards,
                     n_actions, init, horizon)


def random_factored_mdp(rng: np.random.Generator, cardinality: tuple[int, ...] = (2, 3, 2), n_actions: int = 3,
                        max_parents: int = 2, horizon: int = 4, deterministic: bool = False) -> FactoredMDP:
    """A random factored MDP: each variable reads itself plus up to ``max_parents - 1`` others."""
    n = len(cardinality)
    parents, tables = [], []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        extra = rng.choice(others, size=min(max_parents - 1, len(others)), replace=False) if max_parents > 1 else []
        par = tuple(sorted({i, *map(int, extra)}))
        shape = tuple(cardinality[p] for p in par) + (n_actions,)
        parents.append(par)
        tables.append(_random_distributions(rng, shape, cardinality[i], deterministic))
    rewards = []
    for i in range(n):
        rewards.append(((i,), np.repeat(rng.normal(size=(cardinality[i], 1)), n_actions, axis=1)))
    rewards.append(((), rng.normal(size=(n_actions,)) * 0.3))
    init = [int(rng.integers(c)) for c in cardinality]
    return build_mdp("random_factored", list(cardinality), parents, tables, rewards, n_actions, init, horizon)


# ------------------------------------------------------------------------------------ brute force
def expected_q(model: FlatModel, steps: int) -> np.ndarray:
    """Q*_0(s, a) (S, N_a) of the expected-reward objective over ``steps`` decisions."""
    V = np.zeros(model.R.shape[0])
    Q = model.R.copy()
    for _ in range(steps):
        Q = model.R + np.einsum("ast,t->sa", model.P, V)
        V = Q.max(axis=1)
    return Q


def exponential_q(model: FlatModel, steps: int, lam: float, eps: float = 0.0) -> np.ndarray:
    """Log-space Q_0(s, a) (S, N_a) of exp(lam * return); eps > 0 smooths the max to eps * logsumexp(./eps)."""
    W = np.zeros(model.R.shape[0])
    Q = lam * model.R
    with np.errstate(divide="ignore"):
        for _ in range(steps):
            Q = lam * model.R + logsumexp(np.log(model.P) + W[None, None, :], axis=2).T
            W = Q.max(axis=1) if eps == 0 else eps * logsumexp(Q / eps, axis=1)
    return Q


def maxent_q(model: FlatModel, steps: int, alpha: float) -> np.ndarray:
    """Soft (MaxEnt) Q_0(s, a) (S, N_a): Q = R + P W, W = alpha * logsumexp_a(Q / alpha)."""
    W = np.zeros(model.R.shape[0])
    Q = model.R.copy()
    for _ in range(steps):
        Q = model.R + np.einsum("ast,t->sa", model.P, W)
        W = alpha * logsumexp(Q / alpha, axis=1)
    return Q


def random_rollout_q(model: FlatModel, steps: int) -> np.ndarray:
    """Q_0(s, a) (S, N_a) of "play a now, then uniformly random legal actions"."""
    V = np.zeros(model.R.shape[0])
    Q = model.R.copy()
    for _ in range(steps):
        Q = model.R + np.einsum("ast,t->sa", model.P, V)
        V = Q.mean(axis=1)
    return Q
