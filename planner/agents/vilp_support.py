"""The VI LP columns that the support of ``mu_1`` forces to zero, and the LP without them (exact; issue 11).

A decision fixes the slice-1 singleton marginals ``mu_1`` to the next-state distributions of its first actions, and
many of their values are impossible (navigation's robot is in one cell, crossing_traffic's robot too). An impossible
value pins columns to zero in every feasible solution of the LP (``planner.agents.vilp_model`` names the rows):

* a marginal ``mu_t^v(x) = 0`` pins every cell ``m_g`` whose context fixes v to x: for x < card - 1 row (b) sums
  those cells (all >= 0) to at most ``mu_t^v(x)``; for the last value, subtracting the rows (b) of the other values
  and (w) from the factor's total mass (1, by (a) and (c)) leaves ``sum_{g: ctx_j = x} m_g <= mu_t^v(x)``;
* it pins the aggregated free-parent marginal ``W_j(x)`` (row (b)), and ``W_j`` is pinned when every cell in which
  j is free is pinned (row (w));
* ``mu_{t+1}^v(x)`` is pinned when every cell of v's transition factor with ``T_v(x | g) > 0`` is (row (d)), and an
  intermediate's value likewise through its own slice's factor (row (i)).

Starting from the values no first action of the decision reaches at slice 1, ``alive_columns`` applies these rules
slice after slice (a fixpoint within a slice, for intermediates read by other intermediates) and keeps the rest.
Dropping pinned columns changes no feasible point's other coordinates, so the reduced LP has the same value for every
first action whose ``mu_1`` lies in the support used, and the same dual bounds between them (their ``mu_1`` differ
only on kept columns). Rows left without a column are dropped (they read 0 = 0). Measured at lookahead 9 on the
first decision of the agent's own episode (kept / all columns): navigation_10 8643 / 24056 (cold solve 1.2 s instead
of 15.7 s, the same value to 1e-13), crossing_traffic_10 7962 / 16030 (0.9 s instead of 4.3 s), traffic_10
3936 / 6832, recon_10 7473 / 9745, skill_teaching_10 11702 / 13368, game_of_life_10 and sysadmin_10 none dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from planner.agents.vilp_factors import Factor, Layout
from planner.agents.vilp_model import LPModel
from planner.mdp import FactoredMDP


@dataclass(frozen=True)
class SliceMaps:
    """How the columns of one slice (local indices, in ``build_model``'s order ``[mu | q | factor blocks]``) depend
    on the slice's marginals.

    ``needs`` (n_cols, n_mu): column c is pinned when a marginal value it reads is pinned (a ``mu`` column reads
    itself, a cell its fixed parent values, a ``W_j(x)`` column its value); ``is_w`` (n_cols,) marks the ``W``
    columns and ``free_in`` (n_cols, n_cols) their cells in which the position is free; ``computes`` (n_mu, n_cols):
    the cells of the slice's intermediate factors with ``T(x | g) > 0`` (rows of the intermediates' values, with
    ``computed`` (n_mu,) marking them); ``succeeds`` (n_mu, n_cols): the same for the next slice's state values
    (transition factors).
    """

    needs: sp.csr_matrix
    is_w: np.ndarray
    free_in: sp.csr_matrix
    computes: sp.csr_matrix
    computed: np.ndarray
    succeeds: sp.csr_matrix
    rounds: int


def slice_maps(mdp: FactoredMDP, factors: tuple[Factor, ...], offsets: np.ndarray) -> SliceMaps:
    """``SliceMaps`` of a slice whose factors are ``factors`` (``offsets`` (n + m + 1,): value offsets of the
    marginals)."""
    n_mu, n = int(offsets[-1]), mdp.n_states
    needs: list[tuple[np.ndarray, np.ndarray]] = [(np.arange(n_mu), np.arange(n_mu))]
    free: list[tuple[np.ndarray, np.ndarray]] = []
    computes: list[tuple[np.ndarray, np.ndarray]] = []
    succeeds: list[tuple[np.ndarray, np.ndarray]] = []
    w_cols: list[np.ndarray] = []
    col = n_mu + mdp.n_actions
    for f in factors:
        m = col + np.arange(f.n_groups)
        cards = np.asarray(f.cards, dtype=np.int64)
        for j, v in enumerate(f.scope):
            fixed = f.context[:, j] >= 0
            needs.append((m[fixed], offsets[v] + f.context[fixed, j]))
        w = col + f.n_groups
        for j in f.free_positions:
            cols = w + np.arange(cards[j] - 1)
            w_cols.append(cols)
            needs.append((cols, offsets[f.scope[j]] + np.arange(cards[j] - 1)))
            cells = m[f.context[:, j] < 0]
            free.append((np.repeat(cols, cells.size), np.tile(cells, cols.size)))
            w += cards[j] - 1
        if f.variable is not None:
            assert f.probs is not None
            g, x = np.nonzero(f.probs)
            (succeeds if f.variable < n else computes).append((offsets[f.variable] + x, m[g]))
        col += f.size

    def matrix(pairs: list[tuple[np.ndarray, np.ndarray]], shape: tuple[int, int]) -> sp.csr_matrix:
        rows = np.concatenate([p[0] for p in pairs]) if pairs else np.zeros(0, np.int64)
        cols = np.concatenate([p[1] for p in pairs]) if pairs else np.zeros(0, np.int64)
        out = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=shape)
        out.sum_duplicates()
        return out

    computes_matrix = matrix(computes, (n_mu, col))
    is_w = np.zeros(col, dtype=bool)
    if w_cols:
        is_w[np.concatenate(w_cols)] = True
    return SliceMaps(matrix(needs, (col, n_mu)), is_w, matrix(free, (col, col)), computes_matrix,
                     np.diff(computes_matrix.indptr) > 0, matrix(succeeds, (n_mu, col)), mdp.n_intermediates + 1)


def _slice_alive(maps: SliceMaps, alive_mu: np.ndarray) -> np.ndarray:
    """The columns (n_cols,) of a slice not pinned by the pinned marginals ``~alive_mu`` (n_mu,); the intermediates'
    values of ``alive_mu`` are narrowed in place to those the slice's cells can compute."""
    for _ in range(maps.rounds):
        alive = (maps.needs @ (~alive_mu).astype(np.float64)) == 0
        alive &= ~maps.is_w | ((maps.free_in @ alive.astype(np.float64)) > 0)
        computed = (maps.computes @ alive.astype(np.float64)) > 0
        narrowed = np.where(maps.computed, alive_mu & computed, alive_mu)
        if np.array_equal(narrowed, alive_mu):
            return alive
        alive_mu[:] = narrowed
    return alive


@dataclass(frozen=True)
class SupportMaps:
    """The ``SliceMaps`` of a layout's interior and last slices, for an ``LPModel`` built from it."""

    interior: SliceMaps
    final: SliceMaps
    n_state_values: int


def support_maps(mdp: FactoredMDP, layout: Layout) -> SupportMaps:
    offsets = np.concatenate([[0], np.cumsum(mdp.extended_cardinality)]).astype(np.int64)
    return SupportMaps(slice_maps(mdp, layout.interior, offsets), slice_maps(mdp, layout.final, offsets),
                       int(offsets[mdp.n_states]))


def alive_columns(maps: SupportMaps, model: LPModel, support: np.ndarray) -> np.ndarray:
    """The columns (n_cols,) of ``model`` not pinned to zero when ``mu_1`` has its support in ``support`` (sum of
    the state variables' cardinalities,) bool."""
    n_mu = maps.interior.needs.shape[1]
    alive = np.zeros(model.n_cols, dtype=bool)
    alive_mu = np.ones(n_mu, dtype=bool)
    alive_mu[:maps.n_state_values] = support
    starts = model.slice_starts
    for t in range(len(starts) - 1):
        s = maps.interior if t < len(starts) - 2 else maps.final
        local = _slice_alive(s, alive_mu)
        assert local.size == starts[t + 1] - starts[t], "the maps do not follow the model's columns"
        alive[starts[t]:starts[t + 1]] = local
        following = np.ones(n_mu, dtype=bool)
        following[:maps.n_state_values] = (s.succeeds @ local.astype(np.float64))[:maps.n_state_values] > 0
        alive_mu = following
    return alive


def reduced_model(model: LPModel, alive: np.ndarray) -> LPModel:
    """``model`` without the columns ``~alive`` (n_cols,) bool and the rows left empty; ``mu1`` lists the kept
    ``mu_1`` columns (new indices) and ``mu1_index`` their positions among the full model's."""
    columns = model.matrix.tocsc()[:, alive]
    rows = np.diff(columns.tocsr().indptr) > 0
    empty = ~rows
    assert np.all((model.row_lb[empty] <= 0) & (model.row_ub[empty] >= 0)), "an empty row excludes zero"
    matrix = columns.tocsr()[rows]
    new_index = np.cumsum(alive) - 1
    kept = alive[model.mu1]
    return replace(model, matrix=matrix, col_lb=model.col_lb[alive], col_ub=model.col_ub[alive],
                   objective=model.objective[alive], row_lb=model.row_lb[rows], row_ub=model.row_ub[rows],
                   mu1=new_index[model.mu1[kept]], mu1_index=model.mu1_index[kept], slice_starts=np.zeros(0, np.int64))
