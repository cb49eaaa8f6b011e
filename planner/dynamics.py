"""Stacked tables: every CPT (or reward term) of a FactoredMDP in one flat array, for vectorized lookups.

A table of shape ``parents_cards + (n_classes, ...)`` flattened in C order has its row for parent values ``x`` and
class ``c`` at ``offset + sum_j x[p_j] * stride_j + c``. Stacking all tables with their offsets turns "look up every
variable's distribution for (state, action)" into one gather.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.mdp import RewardTerm, Transition


@dataclass(frozen=True)
class StackedTables:
    """``m`` tables stacked. ``parent_index`` (m, P) indexes a state extended by one constant-0 slot (index n);
    ``strides`` (m, P); ``class_of`` (m, N_a); ``offsets`` (m,); ``values`` (rows, width), zero-padded."""

    parent_index: np.ndarray
    strides: np.ndarray
    class_of: np.ndarray
    offsets: np.ndarray
    values: np.ndarray

    @classmethod
    def build(cls, tables: Sequence[Transition | RewardTerm], n_states: int, n_actions: int,
              cardinality: np.ndarray, width_axis: bool) -> StackedTables:
        """Stack transitions (``width_axis=True``: the last axis is the value axis) or reward terms (width 1)."""
        m = len(tables)
        max_parents = max((len(t.parents) for t in tables), default=0)
        parent_index = np.full((m, max_parents), n_states, dtype=np.int64)
        strides = np.zeros((m, max_parents), dtype=np.int64)
        class_of = np.zeros((m, n_actions), dtype=np.int64)
        offsets = np.zeros(m, dtype=np.int64)
        width = max((t.table.shape[-1] for t in tables), default=1) if width_axis else 1
        blocks, row = [], 0
        for i, t in enumerate(tables):
            n_classes = t.table.shape[-2] if width_axis else t.table.shape[-1]
            stride = n_classes
            for j in range(len(t.parents) - 1, -1, -1):
                parent_index[i, j] = t.parents[j]
                strides[i, j] = stride
                stride *= int(cardinality[t.parents[j]])
            class_of[i] = t.action_class
            offsets[i] = row
            flat = t.table.reshape(stride, -1)
            padded = np.zeros((stride, width))
            padded[:, : flat.shape[1]] = flat
            blocks.append(padded)
            row += stride
        values = np.concatenate(blocks) if blocks else np.zeros((0, width))
        for arr in (parent_index, strides, class_of, offsets, values):
            arr.setflags(write=False)
        return cls(parent_index, strides, class_of, offsets, values)

    def rows(self, state: np.ndarray, action: int) -> np.ndarray:
        """Row of every table for ``state`` (n,) and flat ``action``: shape (m,)."""
        extended = np.append(state, 0)
        return self.offsets + (extended[self.parent_index] * self.strides).sum(axis=1) + self.class_of[:, action]

    def lookup(self, state: np.ndarray, action: int) -> np.ndarray:
        """The rows' values: shape (m, width)."""
        return self.values[self.rows(state, action)]

    def batch_rows(self, states: np.ndarray) -> np.ndarray:
        """For every state of ``states`` (B, n), every table's row at action class 0: shape (B, m); adding
        ``class_of[:, a]`` gives the rows of flat action a."""
        if not self.offsets.size:
            return np.zeros((states.shape[0], 0), dtype=np.int64)
        extended = np.concatenate([states, np.zeros((states.shape[0], 1), dtype=states.dtype)], axis=1)
        return self.offsets + (extended[:, self.parent_index].astype(np.int64) * self.strides).sum(axis=2)
