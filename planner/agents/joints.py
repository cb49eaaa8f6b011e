"""A factor group's table summed over the product of its parents' marginals, the joint built by successive outer
products.

``planner.agents.marginals`` gathers, for each of a factor's Q parent configurations, the m marginals of that
configuration and multiplies them: m*Q reads and products per batch element. Here the joint of the first j parents,
``P_j = P_{j-1} (x) mu_j``, is built from the previous one, about 2Q products in all and one contiguous read per
parent; the products are taken in the same order, so the joints are the same numbers. On the batches of CSVI (S*N_a
action sequences) this halves the contraction; on small batches (MFVI's few slices) both take about as long, and
MFVI keeps the gathered version with its gradient.

Arrays: flattened marginals ``flat`` (n*C, B), the batch last and contiguous; a group's table (G, L, R*W) with L the
configurations of its left parents, R of its right ones (``marginals._Group``), W per configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.agents.marginals import _Group


@dataclass(frozen=True)
class JointGroup:
    """A ``marginals._Group`` prepared for outer-product joints: ``rows`` holds for the left and the right parents,
    per parent position j, the (G, c_j) rows of ``flat`` with that parent's values; ``table_t`` is the group's table
    transposed, (G, R*W, L), contiguous."""

    group: _Group
    rows: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]
    table_t: np.ndarray

    @classmethod
    def build(cls, group: _Group, n_values: int) -> JointGroup:
        sides = []
        cards = (group.parent_cards[:group.split], group.parent_cards[group.split:])
        for gather, side_cards in zip(group.gather, cards, strict=True):
            parents = gather[:, :, 0] // n_values                                             # (m, G)
            sides.append(tuple(p[:, None] * n_values + np.arange(c)
                               for p, c in zip(parents, side_cards, strict=True)))
        return cls(group, (sides[0], sides[1]), np.ascontiguousarray(np.swapaxes(group.table, 1, 2)))

    def joint(self, side: int, flat: np.ndarray) -> np.ndarray:
        """(G, Q, B): the product of the marginals of the side's parents (0 left, 1 right) in each of their Q joint
        configurations (C order, the first parent slowest); ones without parents."""
        size, b = self.group.size, flat.shape[1]
        rows = self.rows[side]
        if not rows:
            return np.ones((size, 1, b))
        joint = flat[rows[0]]
        for r in rows[1:]:
            joint = (joint[:, :, None, :] * flat[r][:, None, :, :]).reshape(size, -1, b)
        return joint

    def mixed(self, flat: np.ndarray, table_t: np.ndarray | None = None) -> np.ndarray:
        """(G, W, B): ``table_t`` (G, R*W, L; default the group's own table) summed over every parent
        configuration, weighted by its joint probability under ``flat`` (n*C, B)."""
        g, b = self.group.size, flat.shape[1]
        table = self.table_t if table_t is None else table_t
        partial = (table @ self.joint(0, flat)).reshape(g, self.group.right_size, -1, b)     # (G, R, W, B)
        return (partial * self.joint(1, flat)[:, :, None, :]).sum(axis=1)
