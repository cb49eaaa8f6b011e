"""Tabulating a ground expression over its state parents and the legal flat actions.

The expression is evaluated once, vectorized, on a grid: one axis per state parent (of its cardinality: 2 for a
boolean, k for a k-valued enum) and one axis over the distinct restrictions of the legal flat actions to the action
fluents the expression reads; a distribution over the k values of an enum-valued CPF adds a last axis of length k.
Parents along whose axis the table is constant are pruned, and flat actions with identical columns share one action
class, numbered by first occurrence in flat-action order (so class 0 contains noop, row 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner.rddl import expr as E
from planner.rddl.limits import CompileLimitError

MAX_TABLE_ENTRIES = 1 << 24


@dataclass(frozen=True)
class Tabulated:
    """``table``: ``(card[p] for p in parents) + (n_classes,) + values``, where ``values`` is ``(k,)`` for a
    distribution over k values and ``()`` otherwise; ``action_class``: ``(N_a,)``; ``folded_parents``: the state
    fluents the expression mentions, before pruning; ``grid_entries``: the values evaluated (before pruning)."""

    parents: tuple[int, ...]
    action_class: np.ndarray
    table: np.ndarray
    folded_parents: tuple[int, ...]
    grid_entries: int = 0


def first_occurrence_classes(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Renumber integer ``keys`` (N,) by first occurrence: returns ``(classes (N,), first index of each class)``."""
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[inverse.reshape(-1)], first[order]


def _column_ids(columns: np.ndarray) -> np.ndarray:
    """Ids of the distinct columns of ``columns`` (M, U): equal columns get equal ids. One dictionary lookup per
    column (U is a number of action restrictions, small), instead of np.unique over rows of M fields."""
    ids: dict[bytes, int] = {}
    normalized = np.ascontiguousarray((columns + 0.0).T)  # -0.0 -> 0.0
    return np.array([ids.setdefault(col.tobytes(), len(ids)) for col in normalized], dtype=np.int64)


def grid_entries(expr: E.Expr, actions: np.ndarray, cardinality: np.ndarray | None = None, values: int = 0,
                 action_rows: dict[tuple[int, ...], int] | None = None) -> int:
    """The entries ``tabulate`` would evaluate for ``expr``: the joint values of its state parents times the distinct
    restrictions of ``actions`` (N_a, n_af) to the action fluents it reads, times ``max(values, 1)``;
    ``action_rows`` caches the number of distinct restrictions by the action fluents read."""
    action_vars = E.fluents(expr, "action")
    cache = {} if action_rows is None else action_rows
    if action_vars not in cache:
        cache[action_vars] = len(np.unique(actions[:, list(action_vars)], axis=0)) if action_vars else 1
    n_rows = cache[action_vars]
    cards = [2 if cardinality is None else int(cardinality[p]) for p in E.fluents(expr, "state")]
    return math.prod(cards) * n_rows * max(values, 1)


def tabulate(expr: E.Expr, actions: np.ndarray, what: str,
             value: Callable[[E.Expr, E.Env], np.ndarray] = E.evaluate,
             max_entries: int = MAX_TABLE_ENTRIES, cardinality: np.ndarray | None = None,
             values: int = 0) -> Tabulated:
    """Tabulate ``value(expr, env)`` over the state parents of ``expr`` and the flat ``actions`` (N_a, n_af).

    ``cardinality``: ``(n_state,)`` the number of values of every state fluent (all 2 when None); ``values``: the
    length of the last axis ``value`` adds (a distribution over that many values), 0 for none.
    Raises ``CompileLimitError`` (an ``RDDLError``) naming ``what`` when the grid would exceed ``max_entries`` values,
    before building it.
    """
    parents = E.fluents(expr, "state")
    action_vars = E.fluents(expr, "action")
    n_p = len(parents)
    restricted = actions[:, list(action_vars)]
    if action_vars:
        rows, inverse = np.unique(restricted, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
    else:
        rows, inverse = np.zeros((1, 0), dtype=bool), np.zeros(actions.shape[0], dtype=np.int64)
    cards = [2 if cardinality is None else int(cardinality[p]) for p in parents]
    entries = math.prod(cards) * rows.shape[0] * max(values, 1)
    if entries > max_entries:
        raise CompileLimitError(f"{what} reads {n_p} state fluents after folding non-fluents; its table would have "
                        f"{entries} entries (limit {max_entries})")
    state_pos = {p: q for q, p in enumerate(parents)}
    action_pos = {a: r for r, a in enumerate(action_vars)}

    def env(fluent: E.Fluent) -> np.ndarray:
        if fluent.kind == "state":
            q = state_pos[fluent.index]
            shape = [1] * (n_p + 1)
            shape[q] = cards[q]
            return np.arange(cards[q]).reshape(shape)
        return rows[:, action_pos[fluent.index]].astype(np.int64).reshape((1,) * n_p + (-1,))

    tail = (values,) if values else ()
    full_shape = (*cards, rows.shape[0], *tail)
    with np.errstate(divide="ignore", invalid="ignore"):
        grid = np.broadcast_to(np.asarray(value(expr, env), dtype=np.float64), full_shape)
    keep = tuple(q for q in range(n_p)
                 if not all(np.array_equal(grid.take(0, axis=q), grid.take(v, axis=q)) for v in range(1, cards[q])))
    grid = grid[tuple(slice(None) if q in keep else 0 for q in range(n_p))]
    columns = np.moveaxis(grid, len(keep), -1) if tail else grid  # the action axis last
    action_class, first = first_occurrence_classes(_column_ids(columns.reshape(-1, rows.shape[0]))[inverse])
    table = np.ascontiguousarray(np.take(grid, inverse[first], axis=len(keep)))
    return Tabulated(tuple(parents[q] for q in keep), action_class, table, parents, entries)
