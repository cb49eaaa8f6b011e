"""Leaf values for the lookahead planners: the value of the steps left after a K-step window, as reward terms.

A planner that looks ``K`` decisions ahead with ``h`` steps left optimizes ``sum_{t<K} R(s_t, a_t)``; with a leaf it
adds an estimate ``L_r(s_K)`` of the optimal value of the ``r = h - K`` steps after the window (``r = 0``, a window
that ends at the horizon, adds nothing). A leaf is given as *terminal terms*: ``RewardTerm`` tables over the state
at the window's end, one action class each, summed (``terminal_terms(r)``). Because the next-state variables are
independent given (s, a), the expectation of a term over one step, ``E[T(x'_scope) | s, a] = sum_x T(x)
prod_{v in scope} P(x_v | pa_v, a)``, is again an ordinary reward term, over the union of the scope's parents with
the joint action classes of the scope's transitions (``push_back``). So every planner takes a leaf the same way:
``final_rewards(r)`` are extra reward terms of its window's last decision (slice K-1), exact in expectation.

Leaves (``LEAF_OPTION``):

* ``none``: the paper's protocol (the default; stored evaluations replay unchanged).
* ``determinized``: a per-variable linear fit ``L_r(s) = b_r + sum_i w_{r,i}(s_i)`` of the optimal value of the
  most-likely-outcome determinization (``planner.agents.determinization``) over the states of a few seeded episodes
  (half uniformly random, half greedy in the determinization), one least-squares fit per depth up to the depth the
  determinization can be searched (its expansion budget), scaled by ``r / depth`` beyond it. It estimates the value;
  it does not bound it.
* ``exact``: ``V*_r`` from backward induction (``planner.agents.exact``), one term over every variable: the oracle
  for tests and tiny instances.

Leaves are built once per MDP object and shared by every agent (``leaf_for``); final reward terms are cached per
``r``. Planners call ``final_rewards(steps_left - lookahead)`` each decision (MFVI/CSVI agents: the same call; a
planner with a slice for the state after the window may add ``terminal_terms(r)`` there instead).
"""

from __future__ import annotations

import string
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from planner.agents.base import AgentError, Option
from planner.agents.determinization import Determinization, training_states
from planner.mdp import FactoredMDP, RewardTerm

LEAF_NAMES = ("none", "determinized", "exact")
LEAF_OPTION = Option("leaf", str, "none", "value of the steps after the lookahead window, added at its last decision: "
                     "none (the paper's protocol), determinized (per-variable fit of the determinized value), exact "
                     "(V* by backward induction, small instances)", choices=LEAF_NAMES)
_FIT_EPISODES = 32
_FIT_WORK = 20_000          # per training state (the depth rule of Determinization.max_depth)
_FIT_STATES = 256           # at most this many distinct training states (a seeded subsample)
_FIT_BATCH = 16            # roots per determinized search (bounds its memory)
# The exact leaf's tables span every joint assignment of the variables (invariants or not): it stays an oracle for
# small instances, below the exact agent's own limit.
EXACT_LEAF_MAX_STATES = 2**16


def push_back(mdp: FactoredMDP, term: RewardTerm) -> RewardTerm:
    """``E[term(s') | s, a]`` for a term over next-state variables with one action class: a reward term over the
    union of the scope's transition parents, with the joint action classes of the scope's transitions."""
    scope = term.parents
    values = term.table.reshape(term.table.shape[:len(scope)])
    if not scope:
        return RewardTerm((), np.zeros(mdp.n_actions, dtype=np.int32), values.reshape(1), term.label)
    parents = tuple(sorted({p for v in scope for p in mdp.transitions[v].parents}))
    signature = np.stack([mdp.transitions[v].action_class for v in scope], axis=1)                  # (N_a, m)
    joint, action_class = np.unique(signature, axis=0, return_inverse=True)                          # (U, m)
    cards = tuple(int(mdp.cardinality[p]) for p in parents)
    grid = np.indices(cards).reshape(len(parents), -1) if parents else np.zeros((0, 1), dtype=np.int64)
    operands, subscripts = [], []
    letters = iter(string.ascii_letters[2:])
    value_letters = ""
    for j, v in enumerate(scope):
        tr = mdp.transitions[v]
        rows = tr.table[tuple(grid[parents.index(p)] for p in tr.parents)]                          # (Q, K_v, C_v)
        rows = np.broadcast_to(rows, (grid.shape[1],) + tr.table.shape[len(tr.parents):])
        operands.append(rows[:, joint[:, j], :])                                                      # (Q, U, C_v)
        letter = next(letters)
        value_letters += letter
        subscripts.append("ab" + letter)
    expected = np.einsum(",".join(subscripts) + "," + value_letters + "->ab", *operands, values, optimize=True)
    return RewardTerm(parents, action_class.ravel(), expected.reshape(cards + (len(joint),)), term.label)


class Leaf(ABC):
    """The value of the steps after a lookahead window, as terminal terms and as final-decision reward terms."""

    name: str

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        self._final: dict[int, tuple[RewardTerm, ...]] = {}

    @abstractmethod
    def _terminal(self, steps_after: int) -> tuple[RewardTerm, ...]:
        """The terms of ``L_r`` for ``r = steps_after`` >= 1."""

    def terminal_terms(self, steps_after: int) -> tuple[RewardTerm, ...]:
        """``L_r(s_K)`` as terms over the state at the window's end (one action class each); () for ``r = 0``."""
        if steps_after < 0:
            raise ValueError(f"steps_after must be >= 0, got {steps_after}")
        return self._terminal(steps_after) if steps_after else ()

    def final_rewards(self, steps_after: int) -> tuple[RewardTerm, ...]:
        """``E[L_r(s_K) | s_{K-1}, a_{K-1}]`` as reward terms of the window's last decision (cached per r)."""
        if steps_after not in self._final:
            self._final[steps_after] = tuple(push_back(self.mdp, t) for t in self.terminal_terms(steps_after))
        return self._final[steps_after]


class ExactLeaf(Leaf):
    """``V*_r`` of backward induction as one term over all variables (states outside the invariants get 0)."""

    name = "exact"

    def __init__(self, mdp: FactoredMDP) -> None:
        from planner.agents.exact import solver_for

        super().__init__(mdp)
        self.solver = solver_for(mdp, EXACT_LEAF_MAX_STATES)
        self._cards = tuple(int(c) for c in mdp.cardinality)
        self._index = tuple(self.solver.space.states.T)

    def _terminal(self, steps_after: int) -> tuple[RewardTerm, ...]:
        table = np.zeros(self._cards + (1,))
        table[self._index + (0,)] = self.solver.value_table(steps_after)
        return (RewardTerm(tuple(range(self.mdp.n_states)), np.zeros(self.mdp.n_actions, dtype=np.int32), table,
                           f"exact V*_{steps_after}"),)

    def final_rewards(self, steps_after: int) -> tuple[RewardTerm, ...]:
        """Straight from the solver: ``E[V*_r(s') | s, signature]`` over every state (no einsum over the joint)."""
        if not steps_after:
            return ()
        if steps_after not in self._final:
            solver = self.solver
            expected = solver.expected_next_all(solver.value_table(steps_after)).T                  # (S, U)
            table = np.zeros(self._cards + (expected.shape[1],))
            table[self._index] = expected
            self._final[steps_after] = (RewardTerm(tuple(range(self.mdp.n_states)), solver.signature, table,
                                                   f"E[exact V*_{steps_after}]"),)
        return self._final[steps_after]


class DeterminizedLeaf(Leaf):
    """A per-variable least-squares fit of the determinized optimal value (see the module docstring)."""

    name = "determinized"

    def __init__(self, mdp: FactoredMDP, episodes: int = _FIT_EPISODES, work: int = _FIT_WORK) -> None:
        super().__init__(mdp)
        det = Determinization(mdp)
        states = training_states(det, episodes, _FIT_STATES, np.random.default_rng(0))
        self.depth = det.max_depth(work * len(states), mdp.horizon, roots=states)
        targets = np.concatenate([det.values(states[i:i + _FIT_BATCH], self.depth)
                                  for i in range(0, len(states), _FIT_BATCH)], axis=1)              # (D, B)
        n_values = int(mdp.cardinality.max())
        features = np.zeros((len(states), mdp.n_states * n_values + 1))
        features[np.arange(len(states))[:, None], np.arange(mdp.n_states) * n_values + states] = 1.0
        features[:, -1] = 1.0
        weights = np.linalg.lstsq(features, targets.T, rcond=None)[0]                              # (F, D)
        self.offsets = weights[-1]                                                                    # (D,)
        self.weights = weights[:-1].T.reshape(self.depth, mdp.n_states, n_values)                    # (D, n, C)
        self.training_states = states                                                                 # (B, n)

    def _terminal(self, steps_after: int) -> tuple[RewardTerm, ...]:
        d = min(steps_after, self.depth)
        scale = steps_after / d
        terms = [RewardTerm((), np.zeros(self.mdp.n_actions, dtype=np.int32),
                            np.array([scale * self.offsets[d - 1]]), "leaf constant")]
        for i, card in enumerate(self.mdp.cardinality):
            w = scale * self.weights[d - 1, i, :int(card)]
            if np.any(w != w[0]):
                terms.append(RewardTerm((i,), np.zeros(self.mdp.n_actions, dtype=np.int32), w[:, None],
                                        f"leaf {self.mdp.state_names[i]}"))
        return tuple(terms)


_LEAVES: dict[tuple[int, str], tuple[weakref.ref, Leaf]] = {}


def leaf_for(name: str, mdp: FactoredMDP) -> Leaf | None:
    """The shared leaf ``name`` of ``mdp`` (built on first use), or None for ``none``."""
    if name not in LEAF_NAMES:
        raise AgentError(f"unknown leaf {name!r}; leaves are {', '.join(LEAF_NAMES)}")
    if name == "none":
        return None
    key = (id(mdp), name)
    cached = _LEAVES.get(key)
    if cached is not None and cached[0]() is mdp:
        return cached[1]
    leaf: Leaf = ExactLeaf(mdp) if name == "exact" else DeterminizedLeaf(mdp)

    def forget(_ref: weakref.ref, key: tuple[int, str] = key, pop: Callable[..., object] = _LEAVES.pop) -> None:
        pop(key, None)       # bound at definition: the module's globals may be gone when the MDP is freed at exit

    _LEAVES[key] = (weakref.ref(mdp, forget), leaf)
    return leaf
