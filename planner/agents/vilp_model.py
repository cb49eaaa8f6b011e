"""The VI LP of the paper's additive-limit Lemma (Section 3.2), laid out as one sparse matrix per lookahead.

Objective: for a lookahead of ``K`` decisions, maximize sum_{t<K} E[R(s_t, a_t)] over the local polytope. Slice 0 is
not an LP variable: with the state known (a delta ``mu_0``) and the first action ``a0`` fixed, every slice-0
pseudomarginal is forced to the delta at ``(s_pa, class(a0))``, so the slice-0 reward is the constant ``R(s, a0)`` and
the slice-1 singleton marginals are the exact next-state distributions ``mu_1^v = P(x'_v | s, a0)``. The LP therefore
covers slices ``t = 1 .. K-1`` and the state and first action enter only through the bounds of ``mu_1`` (fixed
``lb = ub``): one matrix per (MDP, K, invariants), re-solved for every first action by changing bounds.

Variables per slice t (all >= 0), laid out slice after slice, each slice as ``[mu | q | factor blocks]``:

* ``mu_t^v(x)`` for every variable v and value x < card(v): singleton marginals;
* ``q_t(a)`` for every flat action a: the action marginal shared by every factor of the slice;
* ``p_t^f(pa, c)`` for every factor f of the slice, over its allowed parent assignments ``pa`` (rows of
  ``Factor.assignments``) and its action classes ``c`` (``Factor.action_class``), ``pa``-major.

Factors: at an interior slice (t <= K-2) one factor per transition (scope = the transition's parents); at the last
slice (t = K-1) no transition is needed. Reward terms are read from a factor whose scope contains their parents: with
``host_rewards`` a term sits in a transition factor of an interior slice whose parents include its own (the host's
action classes are refined to the common refinement of both class maps), and terms without a host (all terms at the
last slice) are merged into reward-only factors, a term joining an existing one whose scope contains its parents.
Terms without state parents stay on their own: a factor over the action classes alone is already exact.
Reading several quantities from one pseudomarginal is a tightening of the Lemma's LP (still an upper bound, since the
exact marginals of any policy satisfy it) that makes the LP exact for one-variable MDPs with action-dependent rewards,
where two factors over (x, a) tied only through singletons would let each pick its own conditional policy. Without
``host_rewards`` every reward term is its own factor, as in the Lemma.

Rows (for every slice t = 1 .. K-1):

* (a) ``sum_a q_t(a) = 1``;
* (b) singleton consistency, for every factor f, parent position j (variable v) and value x < card(v) - 1:
  ``sum_{pa: pa_j = x, c} p_t^f(pa, c) = mu_t^v(x)`` (the last value follows from normalization);
* (c) action consistency, for every factor f and class c: ``sum_pa p_t^f(pa, c) = sum_{a in c} q_t(a)``;
* (d) prediction, for t >= 2, every variable v and value x: ``mu_t^v(x) = sum_{pa, c} T_v(x | pa, c) p_{t-1}^v(pa, c)``;
* (e) invariants, for t >= 2: ``sum_{v in G} mu_t^v(1) = 1`` (exactly one) or ``<= 1`` (at most one).

With invariants the factor blocks also drop the parent assignments that violate them (two true members of a group, or
no true member when the whole exactly-one group lies in the scope): their mass is zero under every reachable
distribution, so dropping them is exact for the true marginals and only tightens the relaxation.
Normalization (``sum mu = 1``, ``sum p = 1``) follows from (a), (c) and (d), and ``mu_1`` is fixed to a distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from planner.mdp import FactoredMDP


@dataclass(frozen=True)
class Factor:
    """One pseudomarginal block ``p(pa, c)`` of a slice.

    ``scope`` (d,) state variables; ``assignments`` (n_pa, d) allowed joint parent values; ``action_class`` (N_a,)
    -> class in 0..n_classes-1; ``reward`` (n_pa, n_classes) objective coefficients (sum of the hosted terms);
    ``variable``: the state variable whose transition the factor carries (None for reward-only factors), with
    ``probs`` (n_pa, n_classes, card) = T(x' | pa, c) on the allowed assignments.
    """

    scope: tuple[int, ...]
    assignments: np.ndarray
    action_class: np.ndarray
    n_classes: int
    reward: np.ndarray
    variable: int | None = None
    probs: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.assignments.shape[0]) * self.n_classes


def _assignments(mdp: FactoredMDP, scope: tuple[int, ...], invariants: bool) -> np.ndarray:
    """Joint values (n_pa, d) of ``scope`` in C order, without those that violate an invariant when asked."""
    cards = [int(mdp.cardinality[v]) for v in scope]
    grid = np.indices(cards, dtype=np.int64).reshape(len(scope), -1).T if scope else np.zeros((1, 0), np.int64)
    if not invariants:
        return grid
    keep = np.ones(grid.shape[0], dtype=bool)
    position = {v: j for j, v in enumerate(scope)}
    for inv in mdp.invariants:
        cols = [position[m] for m in inv.members if m in position]
        if not cols:
            continue
        true_count = (grid[:, cols] == 1).sum(axis=1)
        keep &= true_count <= 1
        if inv.kind == "exactly_one" and len(cols) == len(inv.members):
            keep &= true_count == 1
    return grid[keep]


def _refine(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Common refinement of two class maps (N_a,): ``(classes (N_a,), representative flat action per class)``.

    Classes are numbered by first occurrence, so class 0 contains flat action 0.
    """
    pairs = first.astype(np.int64) * (int(second.max()) + 1) + second
    _, first_index, inverse = np.unique(pairs, return_index=True, return_inverse=True)
    order = np.argsort(first_index, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[inverse].astype(np.int32), first_index[order]


def _term_values(term_table: np.ndarray, term_parents: tuple[int, ...], term_class: np.ndarray,
                 scope: tuple[int, ...], assignments: np.ndarray, representatives: np.ndarray) -> np.ndarray:
    """A reward term's table read on a factor's assignments and classes: (n_pa, n_classes)."""
    cols = [scope.index(p) for p in term_parents]
    idx = tuple(assignments[:, j] for j in cols)
    per_class = term_table[idx] if term_parents else np.broadcast_to(term_table, (assignments.shape[0],) +
                                                                   term_table.shape)
    return per_class[:, term_class[representatives]]


@dataclass
class _Draft:
    """A factor under construction (class map and hosted terms still growing)."""

    scope: tuple[int, ...]
    action_class: np.ndarray
    representatives: np.ndarray
    terms: list[int]
    variable: int | None = None

    def refined_size(self, term_class: np.ndarray, n_pa: int) -> int:
        classes, _ = _refine(self.action_class, term_class)
        return n_pa * (int(classes.max()) + 1)

    def host(self, index: int, term_class: np.ndarray) -> None:
        self.action_class, self.representatives = _refine(self.action_class, term_class)
        self.terms.append(index)


def slice_factors(mdp: FactoredMDP, interior: bool, host_rewards: bool, invariants: bool) -> list[Factor]:
    """The factors of one slice: transitions (interior slices only) with their hosted rewards, then reward factors."""
    drafts: list[_Draft] = []
    if interior:
        for v, tr in enumerate(mdp.transitions):
            classes, reps = _refine(tr.action_class, tr.action_class)
            drafts.append(_Draft(tr.parents, classes, reps, [], v))
    n_pa = {}

    def pa_count(scope: tuple[int, ...]) -> int:
        if scope not in n_pa:
            n_pa[scope] = _assignments(mdp, scope, invariants).shape[0]
        return n_pa[scope]

    n_transitions = len(drafts)
    order = sorted(range(len(mdp.rewards)), key=lambda r: (-len(mdp.rewards[r].parents), r))
    for r in order:
        term = mdp.rewards[r]
        if host_rewards and term.parents:
            candidates = [d for d in drafts if set(term.parents) <= set(d.scope)]
            if candidates:
                best = min(candidates, key=lambda d: d.refined_size(term.action_class, pa_count(d.scope)))
                best.host(r, term.action_class)
                continue
        classes, reps = _refine(term.action_class, term.action_class)
        drafts.append(_Draft(term.parents, classes, reps, [r]))
    factors = []
    for k, d in enumerate(drafts):
        assignments = _assignments(mdp, d.scope, invariants)
        n_cls = int(d.action_class.max()) + 1
        reward = np.zeros((assignments.shape[0], n_cls))
        for r in d.terms:
            term = mdp.rewards[r]
            reward += _term_values(term.table, term.parents, term.action_class, d.scope, assignments,
                                   d.representatives)
        probs = None
        if k < n_transitions:
            tr = mdp.transitions[d.variable]
            idx = tuple(assignments[:, j] for j in range(len(d.scope)))
            rows = tr.table[idx] if d.scope else np.broadcast_to(tr.table, (1,) + tr.table.shape)
            probs = rows[:, tr.action_class[d.representatives], :]
        factors.append(Factor(d.scope, assignments, d.action_class, n_cls, reward, d.variable, probs))
    return factors


@dataclass(frozen=True)
class LPModel:
    """The VI LP for one (MDP, lookahead K >= 2, invariants, host_rewards), as sparse arrays.

    ``matrix`` (n_rows, n_cols) CSR; ``col_lb, col_ub, objective`` (n_cols,); ``row_lb, row_ub`` (n_rows,);
    ``mu1`` (sum of cardinalities,) the columns of ``mu_1`` (their bounds encode state and first action, in the
    order of ``value_offsets``: variable v value x at ``value_offsets[v] + x``).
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

    def add(self, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray | float) -> None:
        rows = np.asarray(rows, dtype=np.int64).ravel()
        self.rows.append(rows)
        self.cols.append(np.asarray(cols, dtype=np.int64).ravel())
        self.vals.append(np.broadcast_to(np.asarray(vals, dtype=np.float64), rows.shape).ravel())


def _slice_rows(mdp: FactoredMDP, factors: list[Factor], base: int, offsets: np.ndarray, tri: _Triplets,
                objective: list[tuple[np.ndarray, np.ndarray]]) -> dict[int, tuple[int, Factor]]:
    """Add rows (a)-(c) of one slice whose columns start at ``base``; return variable -> (first col, factor)."""
    n_mu = int(offsets[-1])
    q0 = base + n_mu
    n_a = mdp.n_actions
    row = tri.new_rows(1, 1.0, 1.0)
    tri.add(np.full(n_a, row), q0 + np.arange(n_a), 1.0)
    col = q0 + n_a
    carriers: dict[int, tuple[int, Factor]] = {}
    for f in factors:
        n_pa, n_cls = f.assignments.shape[0], f.n_classes
        block = col + np.arange(n_pa * n_cls).reshape(n_pa, n_cls)
        for j, v in enumerate(f.scope):
            card = int(mdp.cardinality[v])
            first = tri.new_rows(card - 1, 0.0, 0.0)
            values = f.assignments[:, j]
            keep = values < card - 1
            tri.add(np.repeat(first + values[keep], n_cls), block[keep], 1.0)
            tri.add(first + np.arange(card - 1), base + offsets[v] + np.arange(card - 1), -1.0)
        first = tri.new_rows(n_cls, 0.0, 0.0)
        tri.add(np.broadcast_to(first + np.arange(n_cls), (n_pa, n_cls)), block, 1.0)
        tri.add(first + f.action_class, q0 + np.arange(n_a), -1.0)
        objective.append((block.ravel(), f.reward.ravel()))
        if f.variable is not None:
            carriers[f.variable] = (col, f)
        col += n_pa * n_cls
    return carriers


def build_model(mdp: FactoredMDP, lookahead: int, invariants: bool = True, host_rewards: bool = True) -> LPModel:
    """Assemble the VI LP for ``lookahead`` >= 2 decisions (slices 1 .. lookahead-1 in the LP)."""
    if lookahead < 2:
        raise ValueError(f"the VI LP needs a lookahead of at least 2 decisions, got {lookahead}")
    offsets = np.concatenate([[0], np.cumsum(mdp.cardinality)]).astype(np.int64)
    n_mu = int(offsets[-1])
    interior = slice_factors(mdp, True, host_rewards, invariants)
    final = slice_factors(mdp, False, host_rewards, invariants)
    tri = _Triplets()
    objective: list[tuple[np.ndarray, np.ndarray]] = []
    base = 0
    previous: dict[int, tuple[int, Factor]] = {}
    mu1 = np.arange(n_mu)
    for t in range(1, lookahead):
        factors = interior if t < lookahead - 1 else final
        if t >= 2:
            _prediction_rows(mdp, previous, base, offsets, tri)
            if invariants:
                _invariant_rows(mdp, base, offsets, tri)
        previous = _slice_rows(mdp, factors, base, offsets, tri, objective)
        base += n_mu + mdp.n_actions + sum(f.size for f in factors)
    n_cols = base
    matrix = sp.csr_matrix((np.concatenate(tri.vals), (np.concatenate(tri.rows), np.concatenate(tri.cols))),
                           shape=(tri.n_rows, n_cols))
    matrix.sum_duplicates()
    obj = np.zeros(n_cols)
    for cols, vals in objective:
        obj[cols] += vals
    col_lb = np.zeros(n_cols)
    col_ub = np.full(n_cols, np.inf)
    col_ub[mu1] = 0.0
    return LPModel(lookahead, matrix, col_lb, col_ub, obj, np.concatenate(tri.lb), np.concatenate(tri.ub), mu1,
                   offsets)


def _prediction_rows(mdp: FactoredMDP, previous: dict[int, tuple[int, Factor]], base: int, offsets: np.ndarray,
                     tri: _Triplets) -> None:
    """Rows (d): mu_t^v(x) - sum T_v(x | pa, c) p_{t-1}^v(pa, c) = 0 for every variable and value."""
    n_mu = int(offsets[-1])
    first = tri.new_rows(n_mu, 0.0, 0.0)
    tri.add(first + np.arange(n_mu), base + np.arange(n_mu), 1.0)
    for v, (col, f) in previous.items():
        probs = f.probs.reshape(f.size, -1)
        pos, x = np.nonzero(probs)
        tri.add(first + offsets[v] + x, col + pos, -probs[pos, x])


def _invariant_rows(mdp: FactoredMDP, base: int, offsets: np.ndarray, tri: _Triplets) -> None:
    """Rows (e): sum of P(true) over each invariant group, = 1 (exactly one) or <= 1 (at most one)."""
    for inv in mdp.invariants:
        lb = 1.0 if inv.kind == "exactly_one" else -np.inf
        row = tri.new_rows(1, lb, 1.0)
        members = np.asarray(inv.members, dtype=np.int64)
        tri.add(np.full(members.size, row), base + offsets[members] + 1, 1.0)
