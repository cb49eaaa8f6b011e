"""Reward locks: states from which every policy earns the same reward at every step (PROST's reward-lock detection).

A robot that has left the grid in crossing_traffic earns -1 per step whatever it does; one that has reached the goal
in navigation earns 0 forever. In such a state ``s`` the value of ``k`` steps is exactly ``k * R(s, .)``, so a search
can label it solved and spend no trials below it.

Detection is sound by over-approximation (three-valued, as PROST's Kleene states): ``possible[i, v]`` says that
variable i may take value v at some future step. It starts as the current state and grows to a fixpoint: value ``v``
becomes possible when some transition row whose parent values are all possible gives ``v`` a positive probability
under some action. If the reward terms, minimized and maximized over the possible parent values and every action,
have equal sums, every reachable (state, action) has that reward: a lock. An over-approximated set can only miss
locks, never invent one. Possible sets only grow, so the fixpoint stops as soon as the reward range is not a single
value.

Every sweep is vectorized over all tables: each table's parent configurations are listed once as flat indices into
``possible`` (n*C,) (padded with an always-true slot), a configuration is consistent when all its entries are
possible, and the new values of each variable are a ``bincount`` over its consistent rows' supports. Instances whose
tables list more than ``max_configurations`` parent configurations in total are not checked (``enabled`` is False).
"""

from __future__ import annotations

import itertools

import numpy as np

from planner.mdp import FactoredMDP

_TOL = 1e-12
DEFAULT_MAX_CONFIGURATIONS = 200_000


def _configurations(parents: tuple[int, ...], cards: np.ndarray, n_values: int, width: int) -> np.ndarray:
    """(Q, width) flat indices ``parent * C + value`` of every parent configuration of a table (C order, the first
    parent slowest), padded with the always-true slot ``len(cards) * C``."""
    grid = np.array(list(itertools.product(*[range(int(cards[p])) for p in parents])), dtype=np.int64)
    grid = grid.reshape(max(len(grid), 1), len(parents))
    out = np.full((grid.shape[0], width), len(cards) * n_values, dtype=np.int64)
    out[:, :len(parents)] = np.asarray(parents, dtype=np.int64)[None, :] * n_values + grid
    return out


class RewardLockDetector:
    """Per-MDP flat tables for the fixpoint: the parent configurations of every transition with the support of its
    rows over every action class, and of every reward term with its minimum and maximum over action classes."""

    def __init__(self, mdp: FactoredMDP, max_configurations: int = DEFAULT_MAX_CONFIGURATIONS) -> None:
        self.n, self.n_values = mdp.n_states, int(mdp.cardinality.max())
        sizes = [int(np.prod([mdp.cardinality[p] for p in t.parents])) for t in (*mdp.transitions, *mdp.rewards)]
        self.enabled = sum(sizes) <= max_configurations
        if not self.enabled:
            return
        width = max([len(t.parents) for t in (*mdp.transitions, *mdp.rewards)] + [1])
        configs, support = [], []
        for i, tr in enumerate(mdp.transitions):
            configs.append(_configurations(tr.parents, mdp.cardinality, self.n_values, width))
            rows = (tr.table > 0).any(axis=-2).reshape(-1, int(mdp.cardinality[i]))     # (Q_i, card_i)
            padded = np.zeros((rows.shape[0], self.n_values), dtype=bool)
            padded[:, :rows.shape[1]] = rows
            support.append(np.where(padded, i * self.n_values + np.arange(self.n_values)[None, :], -1))
        self.t_configs = np.concatenate(configs)                                          # (Q_t, width)
        self.t_targets = np.concatenate(support)                                          # (Q_t, C), -1 = none
        r_configs, r_low, r_high, r_term = [], [], [], []
        for r, term in enumerate(mdp.rewards):
            table = term.table.reshape(-1, term.table.shape[-1])
            r_configs.append(_configurations(term.parents, mdp.cardinality, self.n_values, width))
            r_low.append(table.min(axis=1))
            r_high.append(table.max(axis=1))
            r_term.append(np.full(table.shape[0], r))
        self.n_terms = len(mdp.rewards)
        self.r_configs = np.concatenate(r_configs) if r_configs else np.zeros((0, width), dtype=np.int64)
        self.r_low = np.concatenate(r_low) if r_low else np.zeros(0)
        self.r_high = np.concatenate(r_high) if r_high else np.zeros(0)
        self.r_term = np.concatenate(r_term) if r_term else np.zeros(0, dtype=np.int64)

    def _reward_ranges(self, possible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row of ``possible`` (B, n*C + 1): the sum over reward terms of their minimum and maximum over the
        consistent parent configurations and every action, (B,) each."""
        b = possible.shape[0]
        if not self.n_terms:
            return np.zeros(b), np.zeros(b)
        ok = possible[:, self.r_configs].all(axis=2)                                     # (B, Q_r)
        slot = (np.arange(b)[:, None] * self.n_terms + self.r_term[None, :])[ok]
        low = np.full(b * self.n_terms, np.inf)
        high = np.full(b * self.n_terms, -np.inf)
        np.minimum.at(low, slot, np.broadcast_to(self.r_low, ok.shape)[ok])
        np.maximum.at(high, slot, np.broadcast_to(self.r_high, ok.shape)[ok])
        return low.reshape(b, -1).sum(axis=1), high.reshape(b, -1).sum(axis=1)

    def lock_rewards(self, states: np.ndarray) -> np.ndarray:
        """For every state of ``states`` (B, n): its per-step reward if it is a reward lock, else NaN (not a lock,
        not provably one, or the detector is disabled for this instance)."""
        b = states.shape[0]
        out = np.full(b, np.nan)
        if not self.enabled or not b:
            return out
        possible = np.zeros((b, self.n * self.n_values + 1), dtype=bool)
        possible[:, -1] = True
        possible[np.arange(b)[:, None], np.arange(self.n) * self.n_values + np.asarray(states, dtype=np.int64)] = True
        active = np.arange(b)
        count = possible.sum(axis=1)
        while active.size:
            low, high = self._reward_ranges(possible[active])
            constant = high - low <= _TOL * np.maximum(1.0, np.abs(low))
            active, low, count = active[constant], low[constant], count[constant]
            if not active.size:
                break
            rows, configs = np.nonzero(possible[active][:, self.t_configs].all(axis=2))     # consistent (state, config)
            targets = self.t_targets[configs]                                              # (K, C)
            keep = targets >= 0
            possible[np.broadcast_to(active[rows][:, None], targets.shape)[keep], targets[keep]] = True
            grown = possible[active].sum(axis=1)
            settled = grown == count
            out[active[settled]] = low[settled]
            active, count = active[~settled], grown[~settled]
        return out
