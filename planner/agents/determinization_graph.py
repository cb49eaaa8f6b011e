"""The determinization's successor graph, kept across searches: ``Determinization.search`` without re-expanding the
states an earlier search met.

``Determinization.search`` expands every layer of a root's determinized tree with numpy calls over the layer's
states, also when a search from a neighbouring root expanded the same states a moment before (on
crossing_traffic_5, 35 layers of about 26 states each per new THTS node). ``DeterminizedGraph`` numbers the states
as they are met and keeps, per state, its rewards under every flat action and, once it is expanded, the numbers of
its successors, so a search walks its layers as gathers over those numbers and expands only the states it meets for
the first time (in one batch per layer). Its answers are those of ``Determinization.search`` bit for bit: the same
layers (the distinct states reachable in j steps, in another order), the same rewards of the same states, the same
sums and maxima, and the same ``SEARCH_WORK_CAP`` (the work counts the layers' distinct states).

The graph is a cache of a pure function of the state: it is emptied before a search once it holds more than
``capacity`` states, which changes the time a search takes, never its answer.

Arrays: states ``(B, n)`` of ``state_dtype(mdp)``; ``rewards`` ``(N, N_a)`` and ``succ`` ``(N, N_a)`` (int64, -1 before
the state is expanded) over the graph's N states.
"""

from __future__ import annotations

import numpy as np

from planner.agents.determinization import (
    LAYER_WORK,
    SEARCH_WORK_CAP,
    Determinization,
    SearchResult,
    back_up,
    unique_rows,
)


class DeterminizedGraph:
    """The states a determinized search met, their rewards and (expanded ones) successors; ``search`` answers as
    ``Determinization.search``."""

    def __init__(self, det: Determinization, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.det, self.capacity = det, capacity
        self.clear()

    def clear(self) -> None:
        """Forget every state."""
        n, n_a = self.det.mdp.n_states, self.det.mdp.n_actions
        self.index: dict[bytes, int] = {}
        self._size = 0
        self._states = np.zeros((0, n), dtype=self.det.dtype)
        self._rewards = np.zeros((0, n_a))
        self._succ = np.zeros((0, n_a), dtype=np.int64)
        self._rewarded = np.zeros(0, dtype=bool)

    def __len__(self) -> int:
        return self._size

    def search(self, states: np.ndarray, depth: int) -> SearchResult:
        """``Determinization.search(states, depth)``: ``depth`` >= 1 steps from every root of ``states`` (B, n)."""
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if self._size > self.capacity:
            self.clear()
        roots = np.asarray(states, dtype=self.det.dtype)
        expansion = self.det.expand(roots)
        layer = self._number(roots)
        at = np.flatnonzero(self._succ[layer, 0] < 0)
        if at.size:                                      # the roots' own expansion gives their successors
            self._link(layer[at], self.det.successors(expansion)[at], expansion.rewards[at])
        layer_rewards, layer_links = [expansion.rewards], []
        work_per_state = self.det.work_per_state
        spent = layer.shape[0] * work_per_state + LAYER_WORK
        for _ in range(1, depth):
            self._expand(layer)
            nxt, inverse = np.unique(self._succ[layer], return_inverse=True)
            spent += nxt.size * work_per_state + LAYER_WORK
            if spent > SEARCH_WORK_CAP:
                break
            layer_links.append(inverse.reshape(layer.shape[0], -1))
            layer = nxt
            self._reward(layer)
            layer_rewards.append(self._rewards[layer])
        return back_up(expansion, layer_rewards, layer_links)

    def _number(self, states: np.ndarray) -> np.ndarray:
        """The numbers (B,) of the states (B, n), numbering those met for the first time."""
        index, out = self.index, np.empty(len(states), dtype=np.int64)
        new: list[int] = []
        for j, row in enumerate(states):
            key = row.tobytes()
            number = index.get(key)
            if number is None:
                number = index[key] = self._size + len(new)
                new.append(j)
            out[j] = number
        if new:
            self._append(states[new])
        return out

    def _append(self, states: np.ndarray) -> None:
        """Room for the states (M, n) just numbered (doubling the arrays), not expanded and without rewards."""
        old, m = self._size, len(states)
        if old + m > len(self._states):
            grown = max(old + m, 2 * len(self._states), 1024)
            n_a = self._rewards.shape[1]
            self._states = np.concatenate([self._states[:old], np.zeros((grown - old, states.shape[1]),
                                                                          dtype=self._states.dtype)])
            self._rewards = np.concatenate([self._rewards[:old], np.zeros((grown - old, n_a))])
            self._succ = np.concatenate([self._succ[:old], np.full((grown - old, n_a), -1, dtype=np.int64)])
            self._rewarded = np.concatenate([self._rewarded[:old], np.zeros(grown - old, dtype=bool)])
        self._states[old:old + m] = states
        self._size = old + m

    def _link(self, numbers: np.ndarray, successors: np.ndarray, rewards: np.ndarray) -> None:
        """Record the states ``numbers`` (U,) as expanded: their ``successors`` (U, N_a, n) and
        ``rewards`` (U, N_a)."""
        u, n_a, n = successors.shape
        first, inverse = unique_rows(successors.reshape(u * n_a, n))
        targets = self._number(successors.reshape(u * n_a, n)[first])
        self._succ[numbers] = targets[inverse].reshape(u, n_a)
        self._rewards[numbers] = rewards
        self._rewarded[numbers] = True

    def _expand(self, layer: np.ndarray) -> None:
        """Expand the states of ``layer`` (U,) not expanded yet, in one batch."""
        todo = layer[self._succ[layer, 0] < 0]
        if todo.size:
            expansion = self.det.expand(self._states[todo])
            self._link(todo, self.det.successors(expansion), expansion.rewards)

    def _reward(self, layer: np.ndarray) -> None:
        """The rewards of the states of ``layer`` (U,) that have none yet, in one batch."""
        todo = layer[~self._rewarded[layer]]
        if todo.size:
            self._rewards[todo] = self.det.expand(self._states[todo], transitions=False).rewards
            self._rewarded[todo] = True
