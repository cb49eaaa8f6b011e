"""The VI LP of the paper's additive-limit Lemma (Section 3.2), laid out as one sparse matrix per lookahead.

Objective: for a lookahead of ``K`` decisions, maximize sum_{t<K} E[R(s_t, a_t)] over the local polytope. Slice 0 is
not an LP variable: with the state known (a delta ``mu_0``) and the first action ``a0`` fixed, every slice-0
pseudomarginal is forced to the delta at ``(s_pa, class(a0))``, so the slice-0 reward is the constant ``R(s, a0)`` and
the slice-1 singleton marginals are the exact next-state distributions ``mu_1^v = P(x'_v | s, a0)``. The LP therefore
covers slices ``t = 1 .. K-1`` and the state and first action enter only through the bounds of ``mu_1`` (fixed
``lb = ub``): one matrix per (MDP, K, invariants), re-solved for every first action by changing bounds.

The factors of a slice (``planner.agents.vilp_factors``): one per transition at interior slices (t <= K-2), with
the reward terms hosted in them, and reward-only factors; at the last slice only reward factors. Each factor is a set
of cells g (a context of fixed parent values, the other parents free, under one action class c(g)) with a mass
``m_g`` each and, for every parent j free in some cell, an aggregated marginal ``W_j(x)``; without compression every
cell is one (parent assignment, class) pair, and then ``m_g`` is the Lemma's pseudomarginal ``q_t^i(x_pa(i), c)``.

Variables per slice t (all >= 0), laid out slice after slice, each slice as ``[mu | q | factor blocks]``:

* ``mu_t^v(x)`` for every variable v and value x < card(v): singleton marginals;
* ``q_t(a)`` for every flat action a: the action marginal shared by every factor of the slice;
* per factor: ``m_g`` (G cells), then ``W_j(x)`` for every free position j, x < card_j - 1.

Rows, for every slice t = 1 .. K-1:

* (a) ``sum_a q_t(a) = 1``;
* (b) singleton consistency, for every factor, parent position j (variable v) and value x < card(v) - 1:
  ``sum_{g: context_j = x} m_g + W_j(x) = mu_t^v(x)`` (the last value follows from normalization);
* (c) action consistency, for every factor and class c: ``sum_{g: c(g) = c} m_g = sum_{a in c} q_t(a)``;
* (w) free marginals, for every free position j: ``sum_{x < card_j - 1} W_j(x) <= sum_{g: j free} m_g``;
* (d) prediction, for t >= 2, every variable v and value x: ``mu_t^v(x) = sum_g T_v(x | g) m_g`` over the
  transition factor of v at slice t-1;
* (e) invariants, for t >= 2: ``sum_{v in G} mu_t^v(1) = 1`` (exactly one) or ``<= 1`` (at most one).

* (i) intermediates, for t >= 1, every intermediate v with a factor in slice t and value x: ``mu_t^v(x) = sum_g
  T_v(x | g) m_g`` over that factor of the *same* slice (an intermediate of the last slice that no reward reads has
  no factor there, and its marginal columns are free). The (d) rows cover the state variables only.

Objective: ``sum_{t, factor, g} r(g) m_g`` (plus the constant ``R(s, a0)`` added by the agent).
Normalization (``sum mu = 1``, ``sum m = 1``) follows from (a), (c) and (d), and ``mu_1`` is fixed to a distribution.
Why it is an upper bound: the exact marginals of any policy (state-dependent, non-stationary) satisfy every row, the
invariant rows, the intermediates' rows and the pruned assignments included, so ``LP(a0) >= Q*_K(s, a0)``. For a
one-variable MDP the hosted layout is the exact occupancy LP of the paper's Corollary, so ``LP(a0) = Q*_K(s, a0)``
(also with an intermediate between the variable and its dynamics, a chain per slice).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from planner.agents.vilp_factors import Factor, Layout
from planner.mdp import FactoredMDP


@dataclass(frozen=True)
class LPModel:
    """The VI LP for one (MDP, layout, lookahead K >= 2), as sparse arrays.

    ``matrix`` (n_rows, n_cols) CSR; ``col_lb, col_ub, objective`` (n_cols,); ``row_lb, row_ub`` (n_rows,);
    ``mu1`` (sum of the state variables' cardinalities,) the columns of ``mu_1``, whose bounds encode state and first
    action (variable v value x at position ``value_offsets[v] + x``; ``value_offsets`` (n + m + 1,) counts the
    intermediates' values after the state variables'); ``mu1_index`` (len(mu1),) the position of each among those
    values (all of them, in order, unless ``planner.agents.vilp_support`` dropped some); ``slice_starts`` (K,) the
    first column of each slice 1 .. K-1 and the number of columns (empty in a reduced model).
    """

    lookahead: int
    matrix: sp.csr_matrix
    col_lb: np.ndarray
    col_ub: np.ndarray
    objective: np.ndarray
    row_lb: np.ndarray
    row_ub: np.ndarray
    mu1: np.ndarray
    value_offsets: np.ndarray
    mu1_index: np.ndarray
    slice_starts: np.ndarray

    @property
    def n_cols(self) -> int:
        return int(self.matrix.shape[1])

    @property
    def n_rows(self) -> int:
        return int(self.matrix.shape[0])


class _Triplets:
    """COO accumulator of (row, col, value) chunks and row bounds."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.lb: list[np.ndarray] = []
        self.ub: list[np.ndarray] = []
        self.n_rows = 0

    def new_rows(self, count: int, lb: float, ub: float) -> int:
        first = self.n_rows
        self.n_rows += count
        self.lb.append(np.full(count, lb))
        self.ub.append(np.full(count, ub))
        return first

    def add(self, rows: np.ndarray | int, cols: np.ndarray, vals: np.ndarray | float) -> None:
        cols = np.asarray(cols, dtype=np.int64).ravel()
        self.rows.append(np.broadcast_to(np.asarray(rows, dtype=np.int64).ravel(), cols.shape))
        self.cols.append(cols)
        self.vals.append(np.broadcast_to(np.asarray(vals, dtype=np.float64), cols.shape).ravel())


def _factor_rows(f: Factor, col: int, base: int, q0: int, offsets: np.ndarray, tri: _Triplets,
                 objective: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Rows (b), (c), (w) and the objective of factor ``f`` whose columns start at ``col``."""
    m = col + np.arange(f.n_groups)
    cards = np.asarray(f.cards, dtype=np.int64)
    free = f.free_positions
    w_first = col + f.n_groups + np.concatenate([[0], np.cumsum(cards[free] - 1)])[:-1]
    # (b) singleton consistency, values 0 .. card-2 of every parent position
    first_b = tri.new_rows(int(np.sum(cards - 1)), 0.0, 0.0)
    row_of_position = first_b + np.concatenate([[0], np.cumsum(cards - 1)])[:-1]
    for j, v in enumerate(f.scope):
        values = f.context[:, j]
        hit = (values >= 0) & (values < cards[j] - 1)
        tri.add(row_of_position[j] + values[hit], m[hit], 1.0)
        tri.add(row_of_position[j] + np.arange(cards[j] - 1), base + offsets[v] + np.arange(cards[j] - 1), -1.0)
    # (c) action consistency
    first_c = tri.new_rows(f.n_classes, 0.0, 0.0)
    tri.add(first_c + f.cell_class, m, 1.0)
    tri.add(first_c + f.action_class, q0 + np.arange(f.action_class.size), -1.0)
    # W_j enters row (b) of parent j and (w): sum_x W_j(x) <= mass of the cells where j is free
    if free.size:
        first_w = tri.new_rows(free.size, -np.inf, 0.0)
        for k, j in enumerate(free):
            w_cols = w_first[k] + np.arange(cards[j] - 1)
            tri.add(row_of_position[j] + np.arange(cards[j] - 1), w_cols, 1.0)
            tri.add(first_w + k, w_cols, 1.0)
            tri.add(first_w + k, m[f.context[:, j] < 0], -1.0)
    objective.append((m, f.reward))


def _slice_rows(mdp: FactoredMDP, factors: tuple[Factor, ...], base: int, offsets: np.ndarray, tri: _Triplets,
                objective: list[tuple[np.ndarray, np.ndarray]]) -> dict[int, tuple[int, Factor]]:
    """Rows (a), (b), (c), (w) of one slice whose columns start at ``base``; return variable -> (first col, factor)."""
    q0 = base + int(offsets[-1])
    row = tri.new_rows(1, 1.0, 1.0)
    tri.add(row, q0 + np.arange(mdp.n_actions), 1.0)
    col = q0 + mdp.n_actions
    carriers: dict[int, tuple[int, Factor]] = {}
    for f in factors:
        _factor_rows(f, col, base, q0, offsets, tri, objective)
        if f.variable is not None:
            carriers[f.variable] = (col, f)
        col += f.size
    return carriers


def _prediction_rows(previous: dict[int, tuple[int, Factor]], base: int, offsets: np.ndarray, n_states: int,
                     tri: _Triplets) -> None:
    """Rows (d): mu_t^v(x) - sum T_v(x | g, c) m_g(c) = 0 for every state variable and value, over the factors
    ``previous`` of slice t-1 (its intermediates' factors are skipped)."""
    n_mu = int(offsets[n_states])
    first = tri.new_rows(n_mu, 0.0, 0.0)
    tri.add(first + np.arange(n_mu), base + np.arange(n_mu), 1.0)
    for v, (col, f) in previous.items():
        if v >= n_states:
            continue
        assert f.probs is not None  # transition factors carry T(x' | cell)
        pos, x = np.nonzero(f.probs)
        tri.add(first + offsets[v] + x, col + pos, -f.probs[pos, x])


def _intermediate_rows(carriers: dict[int, tuple[int, Factor]], base: int, offsets: np.ndarray, n_states: int,
                       tri: _Triplets) -> None:
    """Rows (i): mu_t^v(x) - sum T_v(x | g, c) m_g(c) = 0 for every intermediate v with a factor among ``carriers``
    of slice t (the same slice) and every value x."""
    for v, (col, f) in sorted(carriers.items()):
        if v < n_states:
            continue
        assert f.probs is not None  # intermediate factors carry T(y | cell)
        card = int(offsets[v + 1] - offsets[v])
        first = tri.new_rows(card, 0.0, 0.0)
        tri.add(first + np.arange(card), base + offsets[v] + np.arange(card), 1.0)
        pos, x = np.nonzero(f.probs)
        tri.add(first + x, col + pos, -f.probs[pos, x])


def _invariant_rows(mdp: FactoredMDP, base: int, offsets: np.ndarray, tri: _Triplets) -> None:
    """Rows (e): sum of P(true) over each invariant group, = 1 (exactly one) or <= 1 (at most one)."""
    for inv in mdp.invariants:
        row = tri.new_rows(1, 1.0 if inv.kind == "exactly_one" else -np.inf, 1.0)
        tri.add(row, base + offsets[np.asarray(inv.members, dtype=np.int64)] + 1, 1.0)


def build_model(mdp: FactoredMDP, layout: Layout, lookahead: int) -> LPModel:
    """Assemble the VI LP for ``lookahead`` >= 2 decisions (slices 1 .. lookahead-1 in the LP)."""
    if lookahead < 2:
        raise ValueError(f"the VI LP needs a lookahead of at least 2 decisions, got {lookahead}")
    offsets = np.concatenate([[0], np.cumsum(mdp.extended_cardinality)]).astype(np.int64)
    n_mu, n = int(offsets[-1]), mdp.n_states
    tri = _Triplets()
    objective: list[tuple[np.ndarray, np.ndarray]] = []
    base = 0
    previous: dict[int, tuple[int, Factor]] = {}
    starts = []
    for t in range(1, lookahead):
        starts.append(base)
        factors = layout.interior if t < lookahead - 1 else layout.final
        if t >= 2:
            _prediction_rows(previous, base, offsets, n, tri)
            if layout.invariants:
                _invariant_rows(mdp, base, offsets, tri)
        previous = _slice_rows(mdp, factors, base, offsets, tri, objective)
        _intermediate_rows(previous, base, offsets, n, tri)
        base += n_mu + mdp.n_actions + sum(f.size for f in factors)
    matrix = sp.csr_matrix((np.concatenate(tri.vals), (np.concatenate(tri.rows), np.concatenate(tri.cols))),
                           shape=(tri.n_rows, base))
    matrix.sum_duplicates()
    obj = np.zeros(base)
    for cols, vals in objective:
        obj[cols] += vals
    col_ub = np.full(base, np.inf)
    mu1 = np.arange(int(offsets[n]))
    col_ub[mu1] = 0.0
    return LPModel(lookahead, matrix, np.zeros(base), col_ub, obj, np.concatenate(tri.lb), np.concatenate(tri.ub),
                   mu1, offsets, mu1.copy(), np.array(starts + [base], dtype=np.int64))
