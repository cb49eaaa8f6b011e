"""The factors of one VI LP slice: which pseudomarginal blocks exist, what they read and how they are compressed.

A slice has one factor per transition (interior slices only) and reward-only factors. Reward terms are read from a
factor whose scope contains their parents (``host_rewards``): a term sits in a transition factor of an interior slice
whose parents include its own (the host's action classes become the common refinement of both class maps), and
terms without such a host (every term at the last slice) are merged into reward-only factors, a term joining an
existing one whose scope contains its parents. Terms without state parents stay on their own (a factor over the action
classes alone is already exact). Without ``host_rewards`` every reward term is its own factor, as in the Lemma.

Intermediate variables (``FactoredMDP.intermediates``, variables ``n + j`` of the same slice) have a factor of their
own in every interior slice, like a transition whose child lies in its own slice, and in the last slice when a reward
term reads them (directly or through other intermediates); reward terms may be hosted in them. Without intermediates
every factor is the one of earlier versions.

Invariants remove the parent assignments that violate them (two true members of a group, or no true member when the
whole exactly-one group lies in the scope).

Context decomposition (exact): the allowed assignments of a factor are partitioned into *groups*, each the full
product of its *free* parents under fixed values of the others (its context), on which the factor's payload (the
transition rows and rewards of every class) is constant. A group needs only its mass per class ``m_g(c)``: every
objective and prediction term only reads ``m_g``, and its free parents may take any marginals ``w_{g,j}`` of total
mass ``sum_c m_g(c)`` (a product distribution on the group realizes them). Those marginals only enter the singleton
consistency rows of parent j, summed over the groups, so they aggregate exactly into one marginal per free parent:
``W_j(x)`` for x < card_j - 1 with ``sum_x W_j(x) <= sum_{g: j free} sum_c m_g(c)`` (the last value is the slack;
any such ``W_j`` splits back into per-group marginals in proportion to the group masses). So the LP's value is
unchanged while, e.g., a crossing_traffic robot factor shrinks from every obstacle combination to a handful of
groups. Members of invariants in the scope are never free (their allowed combinations are not a product). A factor
keeps its plain layout (one group per assignment) when the decomposition does not shrink it by at least 10%
(``COMPRESS_GAIN``).

Cells per class (``cells="class"``, exact for the same reason): the LP needs a product cell per (group, class) pair
only, so each action class may have groups of its own, cut on that class's payload alone; a class whose transitions
ignore some parents (game_of_life's "set this cell", sysadmin's "reboot") then needs one cell where the shared
decomposition repeats every group of the other classes. A factor takes the per-class cells when they are fewer
(columns plus (w) rows) than the shared ones. Measured at lookahead 9 (interior columns of the factors, shared /
per class): game_of_life_10 6566 / 3667, sysadmin_10 2304 / 1505, crossing_traffic_10 3085 / 2274, recon_10 1312 /
1256, skill_teaching_10 1886 / 1834, navigation_10 unchanged (plain).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from planner.mdp import FactoredMDP, RewardTerm

# A factor is decomposed only when its columns plus the added (w) rows fall below this fraction of its plain columns.
# Measured (CPU seconds per decision, lookahead 9): 0.9 beats 0.5 on game_of_life_5 (1.26 vs 1.90), sysadmin_10
# (4.39 vs 8.37) and skill_teaching_10 (1.79 vs 2.60).
COMPRESS_GAIN = 0.9
# The fewest-groups split tree is computed exactly when the free parents of a factor have at most this many subcubes
# (3^12 for 12 binary parents; a few int64 arrays of this length); beyond, greedily.
MAX_SUBCUBES = 3**12
# The split trees ``decompose`` knows (VI LP's option ``split_tree``).
SPLIT_TREES = ("greedy", "fewest")
# How ``build_layout`` cuts a factor's (assignment, class) pairs into cells: one decomposition per action class, kept
# when smaller than the shared one ("class"), or one decomposition shared by every class ("shared").
CELLS = ("class", "shared")


@dataclass(frozen=True)
class Factor:
    """One pseudomarginal block of a slice: cells, each a context (fixed parent values, the other parents free) under
    one action class, with one LP column ``m_g`` (its mass) each.

    ``scope`` (d,) variables (state variables and intermediates); ``context`` (G, d) the fixed parent values of each
    cell, -1 where the parent is free; ``cell_class`` (G,) the class of each cell; ``action_class`` (N_a,) -> class in
    0..n_classes-1; ``reward`` (G,) objective coefficients (sum of the hosted terms); ``variable``: the state variable
    whose transition the factor carries, or the intermediate (``>= n``, of the factor's own slice) whose table it
    carries (None for reward-only factors), with ``probs`` (G, card) = T(x' | cell).
    """

    scope: tuple[int, ...]
    cards: tuple[int, ...]
    context: np.ndarray
    cell_class: np.ndarray
    action_class: np.ndarray
    n_classes: int
    reward: np.ndarray
    variable: int | None = None
    probs: np.ndarray | None = None

    @property
    def n_groups(self) -> int:
        """Cells (LP columns ``m``)."""
        return int(self.context.shape[0])

    @property
    def free_positions(self) -> np.ndarray:
        """Parent positions that are free in at least one cell (each has one aggregated marginal ``W_j``)."""
        return np.flatnonzero(np.any(self.context < 0, axis=0)) if self.context.size else np.zeros(0, np.int64)

    @property
    def n_marginal_columns(self) -> int:
        """Columns of the aggregated free-parent marginals ``W``: sum over free positions of card - 1."""
        return int(np.sum(np.asarray(self.cards, dtype=np.int64)[self.free_positions] - 1))

    @property
    def size(self) -> int:
        """LP columns of the factor: ``m`` (G) then ``W``."""
        return self.n_groups + self.n_marginal_columns


@dataclass(frozen=True)
class Layout:
    """The factors of an interior slice (t <= K-2) and of the last slice (t = K-1), shared by every lookahead."""

    interior: tuple[Factor, ...]
    final: tuple[Factor, ...]
    invariants: bool


def _assignments(mdp: FactoredMDP, scope: tuple[int, ...], invariants: bool) -> np.ndarray:
    """Joint values (n_pa, d) of ``scope`` in C order, without those that violate an invariant when asked."""
    cards = [int(mdp.extended_cardinality[v]) for v in scope]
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
    """A reward term's table read on a factor's assignments (n_pa, d) and classes: (n_pa, n_classes)."""
    idx = tuple(assignments[:, scope.index(p)] for p in term_parents)
    per_class = term_table[idx] if term_parents else np.broadcast_to(term_table, (assignments.shape[0],) +
                                                                   term_table.shape)
    return per_class[:, term_class[representatives]]


def _depends(assignments: np.ndarray, labels: np.ndarray, j: int, cards: tuple[int, ...]) -> bool:
    """Whether ``labels`` (n,) changes with parent ``j`` when every other parent is held fixed."""
    key = np.zeros(assignments.shape[0], dtype=np.int64)
    for k, card in enumerate(cards):
        if k != j:
            key = key * card + assignments[:, k]
    order = np.lexsort((labels, key))
    ks, ls = key[order], labels[order]
    return bool(np.any((ks[1:] == ks[:-1]) & (ls[1:] != ls[:-1])))


def decompose(assignments: np.ndarray, labels: np.ndarray, fixed_only: np.ndarray,
              cards: tuple[int, ...], tree: str = "greedy") -> tuple[np.ndarray, np.ndarray]:
    """Split the rows of ``assignments`` (n, d) into product groups on which ``labels`` (n,) is constant.

    ``fixed_only`` (d,) marks parents that may never be free; the other parents take every combination under each
    combination of those (``_assignments`` only prunes invariant members). The groups are the leaves of a tree of
    splits, one parent at a time: the parents of ``fixed_only`` first, then the tree with the fewest leaves
    (``tree="fewest"``: ``_fewest_groups``, exact when the subcubes of the free parents number at most
    ``MAX_SUBCUBES``, greedy beyond) or the greedy tree (``tree="greedy"``, the default: ``_greedy_groups``).
    Returns ``(context (G, d) with -1 for free parents, representative row (G,))``.

    The fewest-groups tree gives smaller LPs (game_of_life_10: 6498 -> 4729 interior columns per slice) but GLOP stalls
    on some of them: sysadmin_inst_mdp__10 at lookahead 4, first decision, more than 10 CPU minutes unsolved against
    0.9 s with the greedy tree. So it is opt-in (VI LP's option ``split_tree``) until that is understood.
    """
    if tree not in SPLIT_TREES:
        raise ValueError(f"tree must be one of {', '.join(SPLIT_TREES)}, got {tree!r}")
    n, d = assignments.shape
    free = np.flatnonzero(~fixed_only)
    free_cards = tuple(cards[j] for j in free)
    if tree == "greedy" or int(np.prod([c + 1 for c in free_cards])) > MAX_SUBCUBES:
        return _greedy_groups(assignments, labels, fixed_only, cards)
    fixed = np.flatnonzero(fixed_only)
    _, block = np.unique(assignments[:, fixed], axis=0, return_inverse=True) if fixed.size else \
        (None, np.zeros(n, dtype=np.int64))
    contexts, reps = [], []
    for b in range(int(block.max(initial=-1)) + 1):
        rows = np.flatnonzero(block.ravel() == b)
        sub_context, sub_reps = _fewest_groups(assignments[rows][:, free], labels[rows], free_cards)
        context = np.repeat(assignments[rows[:1]], len(sub_reps), axis=0)
        context[:, free] = sub_context
        contexts.append(context)
        reps.append(rows[sub_reps])
    return np.concatenate(contexts).reshape(-1, d), np.concatenate(reps).astype(np.int64)


def _fewest_groups(assignments: np.ndarray, labels: np.ndarray,
                   cards: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The split tree with the fewest constant leaves over a full product (every row of ``np.ndindex(cards)``
    present once), by dynamic programming over its subcubes: a subcube is a digit per parent, its value or
    ``card`` (free); it is a leaf when its label is constant, else its cost is the cheapest split of one free
    parent (ties: the first parent). Returns ``(context (G, k), representative row (G,))``."""
    k = len(cards)
    if k == 0:
        return np.zeros((1, 0), dtype=np.int64), np.zeros(1, dtype=np.int64)
    radix = tuple(c + 1 for c in cards)
    strides = np.array([int(np.prod(radix[j + 1:])) for j in range(k)], dtype=np.int64)
    digits = np.indices(radix).reshape(k, -1).T                                      # (P, k)
    is_free = digits == np.asarray(cards)
    n_free = is_free.sum(axis=1)
    row_at = np.full(len(digits), -1, dtype=np.int64)
    row_at[assignments @ strides] = np.arange(len(assignments))
    label = np.full(len(digits), -1, dtype=np.int64)                                 # -1: not constant
    dense = np.unique(labels, return_inverse=True)[1].ravel()
    leaf = n_free == 0
    label[leaf] = dense[row_at[leaf]]
    cost = np.where(leaf, 1, 0).astype(np.int64)
    split = np.full(len(digits), -1, dtype=np.int64)
    for f in range(1, k + 1):
        layer = np.flatnonzero(n_free == f)
        best = np.full(len(layer), np.iinfo(np.int64).max)
        same = np.zeros(len(layer), dtype=bool)
        for j in range(k):
            has = is_free[layer, j]
            codes = layer[has]
            children = codes[:, None] - (cards[j] - np.arange(cards[j]))[None, :] * strides[j]
            total = cost[children].sum(axis=1)
            child_labels = label[children]
            constant = np.all(child_labels == child_labels[:, :1], axis=1) & (child_labels[:, 0] >= 0)
            where = np.flatnonzero(has)
            label[codes[constant]] = child_labels[constant, 0]
            same[where[constant]] = True
            better = total < best[where]
            best[where[better]] = total[better]
            split[codes[better]] = j
        best[same] = 1
        cost[layer] = best
    contexts, reps = [], []
    stack = [len(digits) - 1]                                                        # every parent free
    while stack:
        code = stack.pop()
        if label[code] >= 0:
            context = np.where(is_free[code], -1, digits[code])
            contexts.append(context)
            reps.append(row_at[int(np.where(is_free[code], 0, digits[code]) @ strides)])
            continue
        j = split[code]
        stack.extend(code - (cards[j] - x) * strides[j] for x in range(cards[j] - 1, -1, -1))
    return np.array(contexts, dtype=np.int64), np.array(reps, dtype=np.int64)


def _greedy_groups(assignments: np.ndarray, labels: np.ndarray, fixed_only: np.ndarray,
                   cards: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``decompose`` for large scopes: the parents of ``fixed_only`` first, then the parent whose values leave the
    most rows in constant children."""
    n, d = assignments.shape
    contexts, reps = [], []
    stack = [(np.arange(n), np.zeros(d, dtype=bool))]
    while stack:
        rows, fixed = stack.pop()
        sub, lab = assignments[rows], labels[rows]
        pending = [j for j in range(d) if not fixed[j] and fixed_only[j]]
        if pending:
            best = pending[0]
        else:
            need = [j for j in range(d) if not fixed[j] and _depends(sub, lab, j, cards)]
            if not need:
                contexts.append(np.where(fixed, sub[0], -1))
                reps.append(rows[0])
                continue
            scores = []
            for j in need:
                score = 0
                for x in np.unique(sub[:, j]):
                    child = lab[sub[:, j] == x]
                    score += child.size if np.all(child == child[0]) else 0
                scores.append(score)
            best = need[int(np.argmax(scores))]
        split = fixed.copy()
        split[best] = True
        for x in np.unique(sub[:, best])[::-1]:
            stack.append((rows[sub[:, best] == x], split))
    return np.array(contexts, dtype=np.int64).reshape(-1, d), np.array(reps, dtype=np.int64)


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


def _drafts(mdp: FactoredMDP, interior: bool, host_rewards: bool, invariants: bool) -> list[_Draft]:
    drafts: list[_Draft] = []
    if interior:
        for v, tr in enumerate(mdp.transitions):
            classes, reps = _refine(tr.action_class, tr.action_class)
            drafts.append(_Draft(tr.parents, classes, reps, [], v))
    needed = (set(range(mdp.n_states, mdp.n_states + mdp.n_intermediates)) if interior else
              mdp.intermediate_ancestors(tuple(p for term in mdp.rewards for p in term.parents)))
    for v in sorted(needed):
        tr = mdp.intermediates[v - mdp.n_states]
        classes, reps = _refine(tr.action_class, tr.action_class)
        drafts.append(_Draft(tr.parents, classes, reps, [], v))
    n_pa: dict[tuple[int, ...], int] = {}
    for r in sorted(range(len(mdp.rewards)), key=lambda r: (-len(mdp.rewards[r].parents), r)):
        term = mdp.rewards[r]
        if host_rewards and term.parents:
            candidates = [d for d in drafts if set(term.parents) <= set(d.scope)]
            for d in candidates:
                n_pa.setdefault(d.scope, _assignments(mdp, d.scope, invariants).shape[0])
            if candidates:
                best = min(candidates, key=lambda d: d.refined_size(term.action_class, n_pa[d.scope]))
                best.host(r, term.action_class)
                continue
        classes, reps = _refine(term.action_class, term.action_class)
        drafts.append(_Draft(term.parents, classes, reps, [r]))
    return drafts


def _cells_size(context: np.ndarray, cards: tuple[int, ...]) -> int:
    """LP columns ``m`` and ``W`` plus (w) rows of a factor whose cells have ``context`` (G, d)."""
    free = np.any(context < 0, axis=0)
    return context.shape[0] + int(np.sum(free * (np.asarray(cards) - 1))) + int(free.sum())


def _factor(mdp: FactoredMDP, draft: _Draft, invariants: bool, compress: bool, tree: str, cells: str) -> Factor:
    scope = draft.scope
    cards = tuple(int(mdp.extended_cardinality[v]) for v in scope)
    assignments = _assignments(mdp, scope, invariants)
    n_pa = assignments.shape[0]
    n_cls = int(draft.action_class.max()) + 1
    reward = np.zeros((n_pa, n_cls))
    for r in draft.terms:
        term = mdp.rewards[r]
        reward += _term_values(term.table, term.parents, term.action_class, scope, assignments,
                               draft.representatives)
    probs = np.zeros((n_pa, n_cls, 0))
    if draft.variable is not None:
        n = mdp.n_states
        tr = mdp.transitions[draft.variable] if draft.variable < n else mdp.intermediates[draft.variable - n]
        rows = tr.table[tuple(assignments.T)] if scope else np.broadcast_to(tr.table, (1,) + tr.table.shape)
        probs = rows[:, tr.action_class[draft.representatives], :]
    # candidate cells: (context (G, d), class (G,), representative assignment (G,)); plain = every assignment x class,
    # assignment-major
    best: tuple[np.ndarray, np.ndarray, np.ndarray] = (
        np.repeat(assignments, n_cls, axis=0), np.tile(np.arange(n_cls), n_pa), np.repeat(np.arange(n_pa), n_cls))
    if compress and scope:
        members = {m for inv in mdp.invariants for m in inv.members} if invariants else set()
        fixed_only = np.array([v in members for v in scope], dtype=bool)
        payload = np.concatenate([probs.reshape(n_pa, -1), reward], axis=1)
        limit = COMPRESS_GAIN * n_pa * n_cls
        _, labels = np.unique(payload, axis=0, return_inverse=True)
        context, reps = decompose(assignments, labels.ravel(), fixed_only, cards, tree)
        if context.shape[0] * n_cls - context.shape[0] + _cells_size(context, cards) <= limit:
            best = (np.repeat(context, n_cls, axis=0), np.tile(np.arange(n_cls), len(reps)), np.repeat(reps, n_cls))
        if cells == "class" and n_cls > 1:
            parts = []
            for c in range(n_cls):
                _, labels = np.unique(np.column_stack([probs[:, c, :], reward[:, c]]), axis=0, return_inverse=True)
                context, reps = decompose(assignments, labels.ravel(), fixed_only, cards, tree)
                parts.append((context, np.full(len(reps), c), reps))
            per_class = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                         np.concatenate([p[2] for p in parts]))
            size = _cells_size(per_class[0], cards)
            if size <= limit and size < _cells_size(best[0], cards):
                best = per_class
    context, cell_class, reps = best
    return Factor(scope, cards, context.astype(np.int64), cell_class.astype(np.int64), draft.action_class, n_cls,
                  reward[reps, cell_class], draft.variable,
                  None if draft.variable is None else probs[reps, cell_class])


def build_layout(mdp: FactoredMDP, invariants: bool = True, host_rewards: bool = True,
                 compress: bool = True, final_terms: tuple[RewardTerm, ...] = (), tree: str = "greedy",
                 cells: str = "class") -> Layout:
    """The interior and last-slice factors of ``mdp`` (``compress``: context decomposition, exact, with the split
    ``tree`` of ``decompose``, and ``cells`` "class" (groups per action class where smaller) or "shared" (one
    decomposition for every class)); ``final_terms`` are extra reward terms of the last slice only (a leaf value,
    ``planner.agents.leaf``)."""
    if cells not in CELLS:
        raise ValueError(f"cells must be one of {', '.join(CELLS)}, got {cells!r}")
    drafts = _drafts(mdp, True, host_rewards, invariants)
    interior = tuple(_factor(mdp, d, invariants, compress, tree, cells) for d in drafts)
    last = replace(mdp, rewards=mdp.rewards + tuple(final_terms)) if final_terms else mdp
    final = tuple(_factor(last, d, invariants, compress, tree, cells)
                  for d in _drafts(last, False, host_rewards, invariants))
    return Layout(interior, final, invariants)
