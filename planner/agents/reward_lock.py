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

Every sweep is vectorized over the tables and a batch of states: each table's parent configurations are listed once
as flat indices into ``possible`` (n*C,) (padded with an always-true slot), a configuration is consistent when all its
entries are possible, and the new values of each variable are the supports of its consistent rows. A sweep only
revisits the transitions that read a variable whose possible values grew in the previous one. Instances whose
tables list more than ``max_configurations`` parent configurations in total are not checked (``enabled`` is False).

Intermediate variables (``FactoredMDP.intermediates``, variables ``n + j`` of the same slice) have entries in
``possible`` too: after the start and after every sweep they are closed in index order (value ``v`` of intermediate
``j`` is possible when some row of its table whose parent values are all possible gives it a positive probability
under some action), so the transitions and reward terms that read them see an over-approximation of their values at
every step from the state on. Without intermediates nothing changes.
"""

from __future__ import annotations

import itertools

import numpy as np

from planner.mdp import FactoredMDP, Transition

_TOL = 1e-12
DEFAULT_MAX_CONFIGURATIONS = 200_000
_CHEAP = 64
_EXPENSIVE_SWEEPS = 2
_MAX_PATTERNS = 64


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
        self.n, self.m = mdp.n_states, mdp.n_intermediates
        self.n_all = self.n + self.m
        cards = mdp.extended_cardinality
        self.n_values = int(cards.max())
        parent_sets = [t.parents for t in (*mdp.transitions, *mdp.intermediates)] + [t.parents for t in mdp.rewards]
        sizes = [int(np.prod([cards[p] for p in parents])) for parents in parent_sets]
        self.enabled = sum(sizes) <= max_configurations
        self._patterns: list[np.ndarray] = []            # final possible sets of the locks found so far
        self._pattern_rewards: list[float] = []
        if not self.enabled:
            return
        width = max([len(parents) for parents in parent_sets] + [1])
        configs = [_configurations(tr.parents, cards, self.n_values, width) for tr in mdp.transitions]
        support = [self._support(tr, i) for i, tr in enumerate(mdp.transitions)]
        self.t_configs = np.concatenate(configs)                                          # (Q_t, width)
        self.t_targets = np.concatenate(support)                                          # (Q_t, C), -1 = none
        # per intermediate: its configurations (Q_j, width) and their supports (Q_j, C)
        self.y_configs = [_configurations(tr.parents, cards, self.n_values, width) for tr in mdp.intermediates]
        self.y_targets = [self._support(tr, self.n + j) for j, tr in enumerate(mdp.intermediates)]
        ends = np.cumsum([len(c) for c in configs])
        # each transition's configurations
        self.t_rows = [np.arange(end - len(c), end) for c, end in zip(configs, ends, strict=True)]
        # per transition and value: its configurations that give the value a positive probability
        self.t_value_rows = [[rows[self.t_targets[rows, v] >= 0] for v in range(self.n_values)]
                             for rows in self.t_rows]
        readers: list[list[int]] = [[] for _ in range(self.n_all)]
        for i, tr in enumerate(mdp.transitions):
            for p in tr.parents:
                readers[p].append(i)
        self.readers = [np.asarray(r, dtype=np.int64) for r in readers]
        self.cheap = np.array([len(rows) <= _CHEAP for rows in self.t_rows], dtype=bool)
        r_configs, r_low, r_high, r_term = [], [], [], []
        for r, term in enumerate(mdp.rewards):
            table = term.table.reshape(-1, term.table.shape[-1])
            r_configs.append(_configurations(term.parents, cards, self.n_values, width))
            r_low.append(table.min(axis=1))
            r_high.append(table.max(axis=1))
            r_term.append(np.full(table.shape[0], r))
        self.n_terms = len(mdp.rewards)
        self.r_configs = np.concatenate(r_configs) if r_configs else np.zeros((0, width), dtype=np.int64)
        self.r_low = np.concatenate(r_low) if r_low else np.zeros(0)
        self.r_high = np.concatenate(r_high) if r_high else np.zeros(0)
        self.r_term = np.concatenate(r_term) if r_term else np.zeros(0, dtype=np.int64)

    def _support(self, tr: Transition, variable: int) -> np.ndarray:
        """The flat targets ``variable * C + v`` (-1 where none) of every parent configuration of ``tr``: the values
        some action class gives a positive probability, (Q, C)."""
        rows = (tr.table > 0).any(axis=-2).reshape(-1, tr.table.shape[-1])                 # (Q, card)
        padded = np.zeros((rows.shape[0], self.n_values), dtype=bool)
        padded[:, :rows.shape[1]] = rows
        return np.where(padded, variable * self.n_values + np.arange(self.n_values)[None, :], -1)

    def _close(self, possible: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Add to the ``active`` rows of ``possible`` (in place) the intermediates' values that their possible parent
        values allow, in index order: the intermediates whose possible values grew, (len(active), m) bool."""
        grew = np.zeros((len(active), self.m), dtype=bool)
        for j, (configs, targets) in enumerate(zip(self.y_configs, self.y_targets, strict=True)):
            before = possible[active]
            hit, rows = np.nonzero(before[:, configs].all(axis=2))
            chosen = targets[rows]
            keep = chosen >= 0
            after = before.copy()
            after[np.broadcast_to(hit[:, None], chosen.shape)[keep], chosen[keep]] = True
            possible[active] = after
            span = slice((self.n + j) * self.n_values, (self.n + j + 1) * self.n_values)
            grew[:, j] = (after[:, span] != before[:, span]).any(axis=1)
        return grew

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

    def forget(self) -> None:
        """Drop the locks found so far (their final possible sets answer later queries at once)."""
        self._patterns.clear()
        self._pattern_rewards.clear()

    def _sweep(self, possible: np.ndarray, active: np.ndarray, dirty: np.ndarray) -> np.ndarray:
        """One sweep of the ``dirty`` transitions for the ``active`` rows of ``possible`` (updated in place), then
        the intermediates closed: the variables whose possible values grew, as a (len(active), n + m) bool array."""
        before = possible[active]
        # only configurations that could add a value not yet possible (for some state) are worth testing
        missing = (~before[:, :-1]).reshape(len(active), self.n_all, self.n_values).any(axis=0)  # (n + m, C)
        rows = np.concatenate([self.t_value_rows[i][v] for i in dirty for v in np.flatnonzero(missing[i])] +
                              [np.zeros(0, dtype=np.int64)])
        hit, configs = np.nonzero(before[:, self.t_configs[rows]].all(axis=2))             # consistent (state, config)
        targets = self.t_targets[rows[configs]]                                              # (K, C)
        keep = targets >= 0
        after = before.copy()
        after[np.broadcast_to(hit[:, None], targets.shape)[keep], targets[keep]] = True
        possible[active] = after
        grew = (after[:, :-1] != before[:, :-1]).reshape(len(active), self.n_all, self.n_values).any(axis=2)
        if self.m:
            grew[:, self.n:] = self._close(possible, active)
        return grew

    def _readers_of(self, grew: np.ndarray) -> np.ndarray:
        """The transitions reading any variable of ``grew`` (n + m,) bool."""
        changed = np.flatnonzero(grew)
        return np.unique(np.concatenate([self.readers[v] for v in changed])) if changed.size else changed

    def lock_rewards(self, states: np.ndarray) -> np.ndarray:
        """For every state of ``states`` (B, n): its per-step reward if it is a reward lock, else NaN (not a lock,
        not provably one, or the detector is disabled for this instance).

        A state inside the final possible sets of a lock found before is a lock with the same reward (its reachable
        values are inside that fixpoint), so those are answered at once. The fixpoint runs the cheap transitions
        (at most ``_CHEAP`` parent configurations) to stability before each sweep of the expensive ones, and gives up
        (no lock) after ``_EXPENSIVE_SWEEPS`` expensive sweeps.
        """
        b = states.shape[0]
        out = np.full(b, np.nan)
        if not self.enabled or not b:
            return out
        index = np.arange(self.n) * self.n_values + np.asarray(states, dtype=np.int64)      # (B, n)
        if self._patterns:
            inside = np.stack(self._patterns)[:, index].all(axis=2)                        # (L, B)
            known = inside.any(axis=0)
            out[known] = np.asarray(self._pattern_rewards)[inside.argmax(axis=0)[known]]
        else:
            known = np.zeros(b, dtype=bool)
        possible = np.zeros((b, self.n_all * self.n_values + 1), dtype=bool)
        possible[:, -1] = True
        possible[np.arange(b)[:, None], index] = True
        active = np.flatnonzero(~known)
        if self.m and active.size:
            self._close(possible, active)
        dirty = np.ones(self.n, dtype=bool)                  # transitions to (re)compute, per the union of states
        expensive_sweeps = 0
        while active.size:
            low, high = self._reward_ranges(possible[active])
            constant = high - low <= _TOL * np.maximum(1.0, np.abs(low))
            active, low = active[constant], low[constant]
            if not active.size:
                break
            cheap = np.flatnonzero(dirty & self.cheap)
            if cheap.size:
                grew = self._sweep(possible, active, cheap)
                dirty[cheap] = False
            else:
                heavy = np.flatnonzero(dirty)
                if not heavy.size:                           # a fixpoint with one reward everywhere: locks
                    out[active] = low
                    for row in possible[active[:_MAX_PATTERNS - len(self._patterns)]]:
                        self._patterns.append(row.copy())
                    self._pattern_rewards.extend(low[:_MAX_PATTERNS - len(self._pattern_rewards)].tolist())
                    break
                if expensive_sweeps == _EXPENSIVE_SWEEPS:
                    break
                expensive_sweeps += 1
                grew = self._sweep(possible, active, heavy)
                dirty[heavy] = False
            dirty[self._readers_of(np.asarray(grew.any(axis=0)))] = True
        return out
