"""Decomposing a ground expression whose table would be too large into deterministic intermediate variables.

Only an expression whose grid (``tables.grid_entries``) is above the per-table limit is touched, so every table that
compiles without this step compiles to the same bytes. While the grid is too large, the largest n-ary ``or``/``and``
node (the most state variables read; ``exists``/``forall`` ground to these) whose operands each read at most
``BLOCK_ENTRIES`` parent values is split: its operands are grouped greedily, in order, into blocks whose union of
state parents has at most ``BLOCK_ENTRIES`` joint values, each block becomes one boolean intermediate (the same
operator over the block), the intermediates are combined by the same operator in blocks again (a tree of depth
about ``log_b k``), and the root's fluent replaces the node. Intermediate ``j`` is ground state-fluent index
``n + j`` (``Fluent("state", n + j)``): the tables are built by the same ``tabulate``, with the cardinality of the
state extended by the intermediates'. Identical blocks (the same sub-expression in two CPFs) share one
intermediate.

Not decomposed (yet): sums (``+``, RDDL ``sum``), whose blocks would be integer-valued intermediates, and products.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from planner.mdp import Transition
from planner.rddl import expr as E
from planner.rddl.limits import CompileLimitError
from planner.rddl.tables import Tabulated, grid_entries

BLOCK_ENTRIES = 1 << 8
# Splits tried on one expression before it is refused (each split replaces one node; triangle_tireworld needs one).
MAX_SPLITS = 16
_SPLITTABLE = ("or", "and")

Tabulate = Callable[..., Tabulated]


@dataclass
class Intermediates:
    """The intermediates built so far for one compilation: intermediate ``j`` is variable ``n_states + j``, of kind
    ``kinds[j]`` (``planner.mdp.INTERMEDIATE_KINDS``: the RDDL interm-fluents first, then the decompositions)."""

    n_states: int
    cardinality: np.ndarray
    transitions: list[Transition] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)
    _by_expr: dict[E.Expr, int] = field(default_factory=dict)

    @property
    def extended_cardinality(self) -> np.ndarray:
        """``(n + m,)``: the state fluents' cardinalities, then each intermediate's (2 for a boolean one)."""
        own = [int(t.table.shape[-1]) for t in self.transitions]
        return np.concatenate([self.cardinality, np.asarray(own, dtype=np.int64)]).astype(np.int64)

    def add(self, transition: Transition, name: str, kind: str) -> E.Fluent:
        """Append one intermediate; its fluent (``Fluent("state", n + j)``)."""
        self.transitions.append(transition)
        self.names.append(name)
        self.kinds.append(kind)
        return E.Fluent("state", self.n_states + len(self.transitions) - 1)

    def fluent(self, node: E.Expr, owner: str, tabulate: Tabulate, actions: np.ndarray) -> E.Fluent:
        """The intermediate that holds the boolean ``node`` (built on first use, named ``owner~or<j>``, ``owner`` the
        fluent whose CPF it comes from, or ``reward``)."""
        if node not in self._by_expr:
            tab = tabulate(node, actions, f"an intermediate of {owner}", value=E.probability_true,
                           cardinality=self.extended_cardinality)
            p_true = tab.table
            fluent = self.add(Transition(tab.parents, tab.action_class, np.stack([1.0 - p_true, p_true], -1)),
                              f"{owner}~{node.op if isinstance(node, E.Apply) else 'node'}{len(self.names)}",
                              "decomposition")
            self._by_expr[node] = fluent.index
        return E.Fluent("state", self._by_expr[node])


def _value_count(expr: E.Expr, cardinality: np.ndarray) -> int:
    """The joint values of the state parents ``expr`` reads."""
    return math.prod(int(cardinality[p]) for p in E.fluents(expr, "state"))


def _candidates(expr: E.Expr) -> list[E.Apply]:
    """Every ``or``/``and`` node of ``expr`` with at least two operands."""
    found, stack = [], [expr]
    while stack:
        node = stack.pop()
        if isinstance(node, E.Apply):
            if node.op in _SPLITTABLE and len(node.args) > 1 and not E.is_random(node):
                found.append(node)
            stack.extend(node.args)
        elif isinstance(node, E.IfThenElse):
            stack.extend((node.cond, node.then, node.other))
        elif isinstance(node, E.Bernoulli):
            stack.append(node.prob)
        elif isinstance(node, E.KronDelta):
            stack.append(node.value)
        elif isinstance(node, E.Discrete):
            stack.extend(node.probs)
    return found


def _replace(expr: E.Expr, target: E.Expr, by: E.Expr) -> E.Expr:
    """``expr`` with every occurrence of ``target`` replaced by ``by`` (rebuilt without re-folding)."""
    if expr == target:
        return by
    if isinstance(expr, E.Apply):
        return E.Apply(expr.op, tuple(_replace(a, target, by) for a in expr.args))
    if isinstance(expr, E.IfThenElse):
        return E.IfThenElse(_replace(expr.cond, target, by), _replace(expr.then, target, by),
                            _replace(expr.other, target, by))
    if isinstance(expr, E.Bernoulli):
        return E.Bernoulli(_replace(expr.prob, target, by))
    if isinstance(expr, E.KronDelta):
        return E.KronDelta(_replace(expr.value, target, by))
    if isinstance(expr, E.Discrete):
        return E.Discrete(expr.type, tuple(_replace(p, target, by) for p in expr.probs))
    return expr


def _blocks(operands: tuple[E.Expr, ...], cardinality: np.ndarray) -> list[tuple[E.Expr, ...]]:
    """``operands`` grouped in order into blocks whose union of state parents has at most ``BLOCK_ENTRIES`` values."""
    blocks: list[tuple[E.Expr, ...]] = []
    current: list[E.Expr] = []
    reads: set[int] = set()
    for operand in operands:
        mine = set(E.fluents(operand, "state"))
        union = reads | mine
        if current and math.prod(int(cardinality[p]) for p in union) > BLOCK_ENTRIES:
            blocks.append(tuple(current))
            current, union = [], mine
        current.append(operand)
        reads = union
    blocks.append(tuple(current))
    return blocks


def _tree(op: str, operands: tuple[E.Expr, ...], owner: str, store: Intermediates, tabulate: Tabulate,
          actions: np.ndarray) -> E.Expr:
    """The root intermediate of ``op`` over ``operands``, built as a tree of block intermediates."""
    def built(block: tuple[E.Expr, ...]) -> bool:
        return len(block) == 1 and isinstance(block[0], E.Fluent) and block[0].index >= store.n_states

    level = operands
    while True:
        blocks = _blocks(level, store.extended_cardinality)
        fluents = tuple(block[0] if built(block) else store.fluent(E.apply(op, block), owner, tabulate, actions)
                        for block in blocks)
        if len(fluents) == 1:
            return fluents[0]
        level = fluents


def decompose(expr: E.Expr, actions: np.ndarray, what: str, owner: str, store: Intermediates, tabulate: Tabulate,
              max_entries: int, values: int = 0) -> E.Expr:
    """``expr`` unchanged when its grid has at most ``max_entries`` entries, else with its largest splittable nodes
    replaced by intermediates (added to ``store``, named after ``owner``) until it has; ``CompileLimitError`` naming
    ``what`` when no node can be split further or ``MAX_SPLITS`` splits did not suffice."""
    rows: dict[tuple[int, ...], int] = {}
    splits = 0
    while (entries := grid_entries(expr, actions, store.extended_cardinality, values, rows)) > max_entries:
        cards = store.extended_cardinality
        options = [node for node in _candidates(expr)
                   if len(E.fluents(node, "state")) > 1
                   and all(_value_count(a, cards) <= BLOCK_ENTRIES for a in node.args)] if splits < MAX_SPLITS else []
        if not options:
            reason = (f"still too large after {splits} splits into intermediates" if splits else
                      "and no or/and over operands that each read few fluents splits it")
            raise CompileLimitError(f"{what} reads {len(E.fluents(expr, 'state'))} state fluents after folding "
                                    f"non-fluents; its table would have {entries} entries (limit {max_entries}), "
                                    f"{reason}")
        splits += 1
        node = max(options, key=lambda a: (len(E.fluents(a, "state")), len(a.args)))
        expr = _replace(expr, node, _tree(node.op, node.args, owner, store, tabulate, actions))
    return expr
