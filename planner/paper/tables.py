"""Dense construction helpers shared by the paper's experiments and the tests.

* ``build_mdp``: a validated ``FactoredMDP`` from full (uncompressed) tables over ``n_actions`` flat actions (row 0
  noop, row k sets action fluent k-1), each table's identical action slices merged into action classes.
* ``flat_model``: the joint state space enumerated, ``P`` (N_a, S, S) and ``R`` (S, N_a) (small MDPs only).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.mdp import FactoredMDP, Invariant, RewardTerm, Transition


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


def build_mdp(name: str, cardinality: list[int], parents: Sequence[tuple[int, ...]], full_tables: list[np.ndarray],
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
