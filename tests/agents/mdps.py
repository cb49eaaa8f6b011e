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

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from planner.mdp import FactoredMDP, Invariant, RewardTerm, Transition


# ----------------------------------------------------------------------------------------------- construction
def compress_actions(full_table: np.ndarray, action_axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Group the flat actions along ``action_axis`` whose slices are identical.

    Returns ``(action_class (N_a,), table)`` with the action axis replaced by the class axis (classes numbered by
    first occurrence, so class 0 contains flat action 0).
    """
    moved = np.moveaxis(full_table, action_axis, 0)
    classes: list[np.ndarray] = []
    action_class = np.empty(moved.shape[0], dtype=np.int32)
    for a, slab in enumerate(moved):
        for c, existing in enumerate(classes):
            if np.array_equal(existing, slab):
                action_class[a] = c
                break
        else:
            action_class[a] = len(classes)
            classes.append(slab)
    return action_class, np.moveaxis(np.stack(classes), 0, action_axis)


def single_fluent_actions(n_actions: int) -> tuple[tuple[str, ...], np.ndarray]:
    """``n_actions`` flat actions over ``n_actions - 1`` action fluents: row 0 noop, row k sets fluent k-1."""
    fluents = tuple(f"act{k}" for k in range(1, n_actions))
    actions = np.zeros((n_actions, n_actions - 1), dtype=bool)
    actions[np.arange(1, n_actions), np.arange(n_actions - 1)] = True
    return fluents, actions


def build_mdp(name: str, cardinality: list[int], parents: list[tuple[int, ...]], full_tables: list[np.ndarray],
              rewards: list[tuple[tuple[int, ...], np.ndarray]], n_actions: int, init_state: list[int],
              horizon: int, invariants: tuple[Invariant, ...] = ()) -> FactoredMDP:
    """Assemble a validated FactoredMDP from full (uncompressed) tables.

    ``full_tables[i]``: ``(card[p] for p in parents[i]) + (n_actions, card[i])``; each reward is
    ``(parents, table (card[p]...) + (n_actions,))``.
    """
    transitions = []
    for par, table in zip(parents, full_tables, strict=True):
        cls, compact = compress_actions(table, len(par))
        transitions.append(Transition(par, cls, compact))
    terms = []
    for par, table in rewards:
        cls, compact = compress_actions(table, len(par))
        terms.append(RewardTerm(par, cls, compact))
    fluents, actions = single_fluent_actions(n_actions)
    return FactoredMDP(
        name=name, domain="synthetic", state_names=tuple(f"x{i}" for i in range(len(cardinality))),
        cardinality=np.array(cardinality), action_fluents=fluents, actions=actions, transitions=tuple(transitions),
        rewards=tuple(terms), init_state=np.array(init_state), horizon=horizon, invariants=invariants,
    ).validate()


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


# ------------------------------------------------------------------------------------ the reactivity MDP
# The paper's "T = 7 time steps" are the states x_1..x_7: six transitions. (With seven, an open-loop plan can do
# better than 0.33 — brute force over all 8^7 sequences gives 0.384 — and the example loses its point.)
REACTIVITY_T = 6


def reactivity_mdp() -> FactoredMDP:
    """The reactivity-avoidance MDP of the paper's appendix.

    Variables: x0 = location (6 values, goal 0), x1 = knob (6 values), x2 = clock (T+1 values, deterministic +1);
    T = REACTIVITY_T transitions.
    Actions 0..5 move the location by +a mod 6 (with probability knob/5; else to the goal), action 6 / 7 turn the knob
    down / up; at the goal or after a knob action the location jumps uniformly to 1..5. The reward is read when the
    clock shows T (the state after T transitions): 1.0 at the goal with the knob at 5, 0.33 at the goal with the knob
    below 5. Horizon T + 1 decisions, so the last decision's reward is that terminal reward.
    Start: location 0, knob 5, clock 0.
    """
    T, n_actions = REACTIVITY_T, 8
    loc = np.zeros((6, 6, n_actions, 6))
    jump = np.array([0.0] + [0.2] * 5)
    for x, k, a in itertools.product(range(6), range(6), range(n_actions)):
        if x == 0 or a >= 6:
            loc[x, k, a] = jump
        else:
            loc[x, k, a, (x + a) % 6] += k / 5
            loc[x, k, a, 0] += 1 - k / 5
    knob = np.zeros((6, n_actions, 6))
    for k, a in itertools.product(range(6), range(n_actions)):
        nxt = k - 1 if a == 6 and k > 0 else k + 1 if a == 7 and k < 5 else k
        knob[k, a, nxt] = 1.0
    clock = np.zeros((T + 1, n_actions, T + 1))
    for c in range(T + 1):
        clock[c, :, min(c + 1, T)] = 1.0
    reward = np.zeros((6, 6, T + 1, n_actions))
    reward[0, 5, T, :] = 1.0
    reward[0, :5, T, :] = 0.33
    return build_mdp("reactivity", [6, 6, T + 1], [(0, 1), (1,), (2,)], [loc, knob, clock],
                     [((0, 1, 2), reward)], n_actions, [0, 5, 0], T + 1)


# ------------------------------------------------------------------------------------ brute force
@dataclass(frozen=True)
class FlatModel:
    """Dense flat model: ``P`` (N_a, S, S), ``R`` (S, N_a), ``states`` (S, n) in C order of the cardinalities."""

    P: np.ndarray
    R: np.ndarray
    states: np.ndarray

    def index(self, state: np.ndarray | list[int]) -> int:
        matches = np.flatnonzero((self.states == np.asarray(state)).all(axis=1))
        return int(matches[0])


def flat_model(mdp: FactoredMDP) -> FlatModel:
    """Enumerate every joint state: P[a, s, s'] = prod_i P(x'_i | pa, a), R[s, a] = sum of the reward terms."""
    states = np.array(list(itertools.product(*[range(int(c)) for c in mdp.cardinality])), dtype=np.int64)
    S, n_a = len(states), mdp.n_actions
    P = np.ones((n_a, S, S))
    R = np.zeros((S, n_a))
    for a in range(n_a):
        for s, state in enumerate(states):
            dists = mdp.next_distributions(state, a)
            probs = np.ones(S)
            for i, dist in enumerate(dists):
                probs *= dist[states[:, i]]
            P[a, s] = probs
            R[s, a] = mdp.reward(state, a)
    return FlatModel(P, R, states)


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
