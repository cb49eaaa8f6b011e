"""A factor's signatures as a decision diagram over its parents, for VBP factors with very many parent configurations.

A factor of a VBP group with parents ``x_0 .. x_{d-1}`` (cardinalities c_j) reads its P = prod c_j configurations only
through their signature s(p) (``vbp_graph.signatures``) and through the parent weights ``exp M(p) = prod_j
exp lambda_j(p_j)``. When s has few *residual functions* (the map of the last d - j parents to the signature, once
the first j are fixed), the configurations are the paths of a layered diagram: level j holds the n_j distinct
residual functions, node i of level j goes to node ``child[j][i, v]`` of level j + 1 with parent j at value v, and
level d holds the signatures. push_your_luck's reward over 20 booleans (2^20 configurations, a product of one term
per boolean) has one node per partial product: at most 8 per level.

On the diagram the sums of the VBP kernel over configurations are forward/backward sums over its edges, each level
scaled by its largest value (a log scale per row), with work ``sum_j n_j c_j`` instead of ``P d cmax`` per (factor,
slice):

* ``forward``: ``alpha_j(i) = log sum`` of ``exp M`` over the prefixes of node i (so ``alpha_d`` at signature s is
  ``log sum_{p: s(p) = s} exp M(p)``);
* ``to_parents``: with ``beta_d(s)`` a log weight per signature and ``beta_j(i) = LSE_v(lambda_j(v) +
  beta_{j+1}(child))``, the log of ``sum_{p: p_j = v} exp(M(p) - lambda_j(v) + beta_d(s(p)))`` for every slot j and
  value v: ``LSE_i(alpha_j(i) + beta_{j+1}(child[j][i, v]))``.

A group of G factors shares one diagram (the union of theirs; factor g starts at ``roots[g]`` and ends at the
signatures ``g * S .. g * S + S - 1`` of level d), and a batch row (factor g, slice t) starts from its own root.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEG = -1e9  # log weight of "no path": finite, so that shifts by a node's maximum stay defined


@dataclass(frozen=True)
class Level:
    """One level of the diagram: ``child`` (n_j, c_j) node of the next level per (node, value); the edges sorted by
    their target (``order`` into the flattened (n_j * c_j) edges, ``starts`` of each target's run, ``targets`` the
    next level's nodes that have an edge)."""

    child: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    targets: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.child.shape[0])


@dataclass(frozen=True)
class Diagram:
    """The union diagram of a group's factors: ``levels`` (d of them), ``roots`` (G,) nodes of level 0,
    ``n_terminals`` = G * S signature nodes at level d (node g * S + s: signature s of factor g), and ``order`` the
    parent slot of each level (the methods take and return the parents' messages in slot order)."""

    levels: tuple[Level, ...]
    roots: np.ndarray
    n_terminals: int
    order: tuple[int, ...]

    @property
    def n_edges(self) -> int:
        """sum_j n_j c_j, the work of one pass per (factor, slice)."""
        return int(sum(level.child.size for level in self.levels))

    @staticmethod
    def smallest(label: np.ndarray, cards: tuple[int, ...], n_signatures: int) -> Diagram:
        """The diagram with the fewer edges of the parents in slot order and in reverse (the width depends on the
        order: chromatic_dice's largest reward term, five dice then six booleans, has 100,744 edges in slot order
        and 4,636 in reverse)."""
        d = len(cards)
        return min((Diagram.build(label, cards, n_signatures, order) for order in (tuple(range(d)),
                                                                                   tuple(range(d))[::-1])),
                   key=lambda diagram: diagram.n_edges)

    @staticmethod
    def build(label: np.ndarray, cards: tuple[int, ...], n_signatures: int, order: tuple[int, ...]) -> Diagram:
        """The diagram of the signatures ``label`` (G, P) (0 .. S - 1 per factor, configurations in C order over
        parents of cardinalities ``cards``) with the parents in ``order`` (slot of each level)."""
        G, P = label.shape
        label = label.reshape((G, *cards)).transpose((0, *(k + 1 for k in order))).reshape(G, P)
        node = (label + n_signatures * np.arange(G)[:, None]).reshape(-1)            # level d: g * S + s
        levels: list[Level] = []
        for c in reversed([cards[k] for k in order]):
            rows = node.reshape(-1, c)
            child, node = np.unique(rows, axis=0, return_inverse=True)
            node = node.reshape(-1)
            levels.append(_level(child, n_next=(levels[-1].n_nodes if levels else G * n_signatures)))
        return Diagram(tuple(reversed(levels)), node.reshape(G), G * n_signatures, tuple(order))

    def forward(self, lam: list[np.ndarray], starts: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """``alpha_0 .. alpha_d``: the sums of the parent weights over the prefixes of every node, for B batch rows
        with ``lam[k]`` (B, c_k) the log messages from parent slot k and ``starts`` (B,) their root nodes. Each level
        is ``(values (B, n_j), log_scale (B,))``, ``alpha_j = values * exp(log_scale)`` with the largest value of a
        row 1 (a node below e^-700 of its level's largest reads 0: never the prefix of a most likely path)."""
        lam = [lam[k] for k in self.order]
        B = starts.shape[0]
        values = np.zeros((B, self.levels[0].n_nodes if self.levels else self.n_terminals))
        values[np.arange(B), starts] = 1.0
        scale = np.zeros(B)
        out = [(values, scale)]
        for j, level in enumerate(self.levels):
            top = lam[j].max(axis=1)
            weights = np.exp(lam[j] - top[:, None])                                          # (B, c_j) in (0, 1]
            edges = (values[:, :, None] * weights[:, None, :]).reshape(B, -1)[:, level.order]   # (B, edges)
            n_next = self.levels[j + 1].n_nodes if j + 1 < len(self.levels) else self.n_terminals
            values = np.zeros((B, n_next))
            values[:, level.targets] = np.add.reduceat(edges, level.starts, axis=1)
            peak = values.max(axis=1)
            values /= peak[:, None]
            scale = scale + top + np.log(peak)
            out.append((values, scale))
        return out

    @staticmethod
    def log(level: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(B, n_j) the log of one level of ``forward`` (-inf where it reads 0)."""
        values, scale = level
        with np.errstate(divide="ignore"):
            return np.log(values) + scale[:, None]

    def to_parents(self, alpha: list[tuple[np.ndarray, np.ndarray]], lam: list[np.ndarray],
                   beta: np.ndarray) -> list[np.ndarray]:
        """For every slot k, (B, c_k): ``log sum`` over the configurations with p_k = v of ``exp(M(p) - lambda_k(v)
        + beta(s(p)))``, from the ``forward`` pass ``alpha``, the parent messages ``lam`` (slot order) and ``beta``
        (B, n_terminals) the log weight of every signature node (NEG where a row has none); -inf where every such
        configuration is below e^-700 of the row's largest."""
        lam = [lam[k] for k in self.order]
        top = beta.max(axis=1)
        values, scale = np.exp(beta - top[:, None]), top                        # beta = values * exp(scale)
        out: list[np.ndarray] = [np.empty(0)] * len(self.levels)
        with np.errstate(divide="ignore"):
            for j in range(len(self.levels) - 1, -1, -1):
                ahead = values[:, self.levels[j].child]                                        # (B, n_j, c_j)
                a_values, a_scale = alpha[j]
                sums = np.matmul(a_values[:, None, :], ahead)[:, 0, :]                         # (B, c_j)
                out[j] = np.log(sums) + (a_scale + scale)[:, None]
                w_top = lam[j].max(axis=1)
                values = np.matmul(ahead, np.exp(lam[j] - w_top[:, None])[:, :, None])[:, :, 0]   # (B, n_j)
                peak = values.max(axis=1)
                values /= peak[:, None]
                scale = scale + w_top + np.log(peak)
        slots: list[np.ndarray] = [np.empty(0)] * len(self.levels)
        for j, k in enumerate(self.order):
            slots[k] = out[j]
        return slots


def _level(child: np.ndarray, n_next: int) -> Level:
    flat = child.reshape(-1)
    order = np.argsort(flat, kind="stable")
    targets, starts = np.unique(flat[order], return_index=True)
    assert targets.size == 0 or targets[-1] < n_next
    return Level(np.ascontiguousarray(child), order, starts, targets)

