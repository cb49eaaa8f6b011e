"""A transposition table of the most-likely-outcome determinization: its values at every depth, over the states it
reaches.

``Determinization.search`` rebuilds a root's whole determinized tree at every call, so a THTS heuristic of depth
``d`` costs the d-step tree of every new node: on recon_1, 1.2 ms at depth 4 and 59 ms at depth 9 per root, while
the determinization reaches only 32,768 states from the initial state (its whole closure, 18 steps deep). The table
keeps those states instead: every state added brings its determinized *closure* (every state the determinization
reaches from it, in any number of steps), each state is expanded once (the index of its successor under every flat
action is kept, and its reward ``R(s, 0)``), and its values

    V_0(s) = 0,    V_k(s) = max_a R(s, a) + V_{k-1}(succ(s, a))    for k = 1 .. depth - 1

are computed once, by backward induction over the states added, from the successors' values (known, or computed in
the same pass). A query of depth ``k`` is then a gather: ``q = R(s, .) + V_{k-1}(succ(s, .))``, the values of
``Determinization.search`` at depth ``k`` (bit for bit: the same sums and maxima of the same rewards) at any depth
up to ``depth``, so a heuristic can look to the end of the horizon. Whether a root's determinized tree
of depth k earns one reward only (``SearchResult.reward_min == reward_max``, a reward lock filter) is kept the same
way, with one byte per (state, depth) (``single``: every action's reward is ``R(s, 0)`` and so is every reward of
every successor's tree of depth k - 1).

The table is a cache of a pure function of (state, depth): which states it holds changes the time a query takes,
never its answer. It holds at most ``capacity`` states; a query whose closure does not fit is answered after the
table is emptied, and if the closure alone does not fit, the query is refused (``None``), so the caller falls back on
another heuristic for it (a pure property of the state, remembered).

Arrays: states ``(B, n)`` of ``state_dtype(mdp)``; ``succ`` ``(N, N_a)`` (int32) over the table's N states;
``value`` and ``single`` ``(depth, N)`` (row k: k steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.agents.determinization import Determinization, Expansion, unique_rows


@dataclass(frozen=True)
class TableResult:
    """A table query of ``depth`` steps from B roots: their ``expansion``, ``q`` (B, N_a) the determinized
    ``depth``-step Q-values and ``one_reward`` (B,) whether each root's determinized tree earns one reward only
    (``SearchResult``'s ``reward_min == reward_max``)."""

    depth: int
    expansion: Expansion
    q: np.ndarray
    one_reward: np.ndarray


class DeterminizedTable:
    """The determinized values ``V_0 .. V_{depth-1}`` of at most ``capacity`` states (closed under the
    determinized successor), grown on demand by ``search``."""

    def __init__(self, det: Determinization, depth: int, capacity: int) -> None:
        if depth < 1 or capacity < 1:
            raise ValueError(f"depth and capacity must be >= 1, got {depth} and {capacity}")
        self.det, self.depth, self.capacity = det, depth, capacity
        self.too_large: set[bytes] = set()             # states whose closure alone exceeds the capacity
        self.clear()

    def clear(self) -> None:
        """Forget every state (the capacity is kept)."""
        n_a = self.det.mdp.n_actions
        self.index: dict[bytes, int] = {}
        self._size = 0
        self._succ = np.zeros((0, n_a), dtype=np.int32)
        self._value = np.zeros((self.depth, 0))
        self._single = np.ones((self.depth, 0), dtype=bool)
        self._first = np.zeros(0)                                   # R(s, 0), the reward of a one-reward tree

    def __len__(self) -> int:
        return self._size

    def search(self, states: np.ndarray, depth: int) -> TableResult | None:
        """``Determinization.search(states, depth)`` for ``depth`` (1 .. ``self.depth``) from the B roots of
        ``states`` (B, n), from the table (adding the closures of the roots it does not hold); None if their
        closures do not fit in an empty table."""
        if not 1 <= depth <= self.depth:
            raise ValueError(f"depth must be in 1 .. {self.depth}, got {depth}")
        states = np.asarray(states, dtype=self.det.dtype)
        indices = self.indices(states)
        if indices is None:
            return None
        expansion = self.det.expand(states)
        succ = self._succ[indices]                                                     # (B, N_a)
        rewards = expansion.rewards
        one = (rewards == rewards[:, :1]).all(axis=1)
        if depth == 1:
            return TableResult(depth=1, expansion=expansion, q=rewards, one_reward=one)
        one &= (self._single[depth - 1][succ] & (self._first[succ] == rewards[:, :1])).all(axis=1)
        return TableResult(depth=depth, expansion=expansion, q=rewards + self._value[depth - 1][succ],
                           one_reward=one)

    def indices(self, states: np.ndarray) -> np.ndarray | None:
        """The table index (B,) of every state of ``states`` (B, n), adding the closures of those it does not
        hold (emptying the table first if they do not fit); None if they do not fit in an empty table."""
        keys = [row.tobytes() for row in states]
        if any(key in self.too_large for key in keys):
            return None
        missing = [j for j, key in enumerate(keys) if key not in self.index]
        if missing and not self._add(states[missing]):
            self.clear()
            if not self._add(states):
                if len(states) == 1:
                    self.too_large.add(keys[0])
                return None
        return np.fromiter((self.index[key] for key in keys), dtype=np.int64, count=len(keys))

    def _add(self, states: np.ndarray) -> bool:
        """Add the determinized closure of ``states`` (B, n) (not held yet) and the values of its states; False
        (and the table unchanged) if the table would exceed its capacity."""
        old = self._size
        first, _ = unique_rows(states)
        frontier = states[np.sort(first)]
        added_keys: list[bytes] = []
        for row in frontier:
            self.index[row.tobytes()] = old + len(added_keys)
            added_keys.append(row.tobytes())
        succ_blocks, reward_blocks = [], []
        while len(frontier):
            expansion = self.det.expand(frontier)
            successors = self.det.successors(expansion).reshape(-1, frontier.shape[1])  # (F * N_a, n)
            first, inverse = unique_rows(successors)
            candidates = successors[first]
            fresh = []
            for j, row in enumerate(candidates):
                key = row.tobytes()
                if key not in self.index:
                    self.index[key] = old + len(added_keys)
                    added_keys.append(key)
                    fresh.append(j)
            if old + len(added_keys) > self.capacity:
                for key in added_keys:
                    del self.index[key]
                return False
            cand_index = np.fromiter((self.index[row.tobytes()] for row in candidates), dtype=np.int64,
                                     count=len(candidates))
            succ_blocks.append(cand_index[inverse].reshape(len(frontier), -1).astype(np.int32))
            reward_blocks.append(expansion.rewards)
            frontier = candidates[fresh]
        self._grow(np.vstack(succ_blocks), np.vstack(reward_blocks))
        return True

    def _grow(self, succ: np.ndarray, rewards: np.ndarray) -> None:
        """Append the states with successors ``succ`` (M, N_a) and ``rewards`` (M, N_a) (indices ``size ..
        size + M - 1``, closed with the table) and compute their values by backward induction."""
        old, m = self._size, len(succ)
        self._reserve(old + m)
        self._size = new = old + m
        self._succ[old:new] = succ
        self._first[old:new] = rewards[:, 0]
        if self.depth < 2:
            return
        uniform = (rewards == rewards[:, :1]).all(axis=1)                              # (M,)
        same = self._first[succ] == rewards[:, :1]                                     # (M, N_a)
        self._value[1, old:new] = rewards.max(axis=1)
        self._single[1, old:new] = uniform
        for k in range(2, self.depth):
            self._value[k, old:new] = (rewards + self._value[k - 1][succ]).max(axis=1)
            self._single[k, old:new] = uniform & (self._single[k - 1][succ] & same).all(axis=1)

    def _reserve(self, size: int) -> None:
        """Room for ``size`` states (doubling the arrays, at most to the capacity)."""
        allocated = len(self._first)
        if size <= allocated:
            return
        grown = min(self.capacity, max(size, 2 * allocated, 1024))
        n = self._size
        succ = np.zeros((grown, self.det.mdp.n_actions), dtype=np.int32)
        first = np.zeros(grown)
        value = np.zeros((self.depth, grown))
        single = np.ones((self.depth, grown), dtype=bool)
        succ[:n], first[:n], value[:, :n], single[:, :n] = self._succ[:n], self._first[:n], self._value[:, :n], \
            self._single[:, :n]
        self._succ, self._first, self._value, self._single = succ, first, value, single
