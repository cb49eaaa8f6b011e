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

Where no ``or``/``and`` node can be split (so every table that compiled before compiles to the same bytes), the largest
deterministic sum (``+``, RDDL ``sum``) over operands that read different state variables is split into a chain of
integer-valued partial sums: its operands are grouped in order into blocks as above, ``p_1`` is the sum of the first
block and ``p_k = p_{k-1} + (the sum of block k)``; each ``p_k`` is one deterministic intermediate whose values are the
integers ``lo .. hi`` its table takes (value index ``v`` is the number ``lo + v``; a partial sum that takes a value
that is not an integer is not split), and the sum's node is replaced by ``p_last + lo``. Products are not decomposed.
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
# A boolean sub-expression whose own grid has at most this many entries may become one intermediate as a whole.
EXTRACT_ENTRIES = 1 << 16
_CONDITIONS = ("and", "or", "not", "<=>", "==", "~=", "<", "<=", ">", ">=")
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

    _by_sum: dict[E.Expr, E.Expr] = field(default_factory=dict)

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


    def truncate(self, m: int) -> None:
        """Drop the intermediates from ``m`` on (those of a split that was given up)."""
        del self.transitions[m:], self.names[m:], self.kinds[m:]
        first = self.n_states + m
        self._by_expr = {k: v for k, v in self._by_expr.items() if v < first}
        self._by_sum = {k: v for k, v in self._by_sum.items() if max(E.fluents(v, "state")) < first}

    def partial_sum(self, node: E.Expr, owner: str, tabulate: Tabulate, actions: np.ndarray,
                    max_entries: int) -> E.Expr | None:
        """``p + lo``: the integer intermediate ``p`` that holds the number ``node`` (its values ``lo .. hi``, built on
        first use, named ``owner~sum<j>``), or None when ``node`` takes a value that is not an integer;
        ``CompileLimitError`` when its one-hot table would have more than ``max_entries`` entries."""
        if node not in self._by_sum:
            tab = tabulate(node, actions, f"a partial sum of {owner}", cardinality=self.extended_cardinality)
            values = tab.table
            if not np.all(np.isfinite(values)) or not np.array_equal(values, np.round(values)):
                return None
            lo, hi = int(values.min()), int(values.max())
            if values.size * (hi - lo + 1) > max_entries:
                raise CompileLimitError(f"a partial sum of {owner} takes {hi - lo + 1} values over a table of "
                                        f"{values.size} rows (limit {max_entries} entries)")
            onehot = np.eye(hi - lo + 1)[(values - lo).astype(np.int64)]
            fluent = self.add(Transition(tab.parents, tab.action_class, onehot), f"{owner}~sum{len(self.names)}",
                              "decomposition")
            self._by_sum[node] = E.apply("+", (fluent, E.Const(float(lo)))) if lo else fluent
        return self._by_sum[node]


def _value_count(expr: E.Expr, cardinality: np.ndarray) -> int:
    """The joint values of the state parents ``expr`` reads."""
    return math.prod(int(cardinality[p]) for p in E.fluents(expr, "state"))


def _candidates(expr: E.Expr, ops: tuple[str, ...] = _SPLITTABLE) -> list[E.Apply]:
    """Every deterministic node of ``expr`` with an operator of ``ops`` and at least two operands."""
    found, stack = [], [expr]
    while stack:
        node = stack.pop()
        if isinstance(node, E.Apply) and node.op in ops and len(node.args) > 1 and not E.is_random(node):
            found.append(node)
        stack.extend(E.children(node))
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


def _sum_chain(node: E.Apply, owner: str, store: Intermediates, tabulate: Tabulate, actions: np.ndarray,
               max_entries: int) -> E.Expr | None:
    """The chain of partial sums that replaces the sum ``node`` (None if a partial sum is not integer-valued)."""
    total: E.Expr | None = None
    built = len(store.transitions)
    for block in _blocks(node.args, store.extended_cardinality):
        part = E.apply("+", block if total is None else (total, *block))
        total = store.partial_sum(part, owner, tabulate, actions, max_entries)
        if total is None:
            store.truncate(built)
            return None
    return total


def decompose(expr: E.Expr, actions: np.ndarray, what: str, owner: str, store: Intermediates, tabulate: Tabulate,
              max_entries: int, values: int = 0) -> E.Expr:
    """``expr`` unchanged when its grid has at most ``max_entries`` entries, else with its largest splittable nodes
    replaced by intermediates (added to ``store``, named after ``owner``) until it has; ``CompileLimitError`` naming
    ``what`` when no node can be split further or ``MAX_SPLITS`` splits did not suffice."""
    rows: dict[tuple[int, ...], int] = {}
    splits = 0
    while (entries := grid_entries(expr, actions, store.extended_cardinality, values, rows)) > max_entries:
        cards = store.extended_cardinality
        whole = min(EXTRACT_ENTRIES, max_entries)  # a node with a grid this small becomes one intermediate
        options = [node for node in _candidates(expr)
                   if len(E.fluents(node, "state")) > 1 and grid_entries(node, actions, cards, 0, rows) > whole
                   and all(_value_count(a, cards) <= BLOCK_ENTRIES for a in node.args)] if splits < MAX_SPLITS else []
        if not options and splits < MAX_SPLITS:
            smaller = (_extract_a_condition(expr, owner, store, tabulate, actions, rows, whole)
                       or _split_a_sum(expr, owner, store, tabulate, actions, max_entries))
            if smaller is not None:
                splits += 1
                expr = smaller
                continue
        if not options:
            reason = (f"still too large after {splits} splits into intermediates" if splits else
                      "and no or/and over operands that each read few fluents, and no integer-valued sum, splits it")
            raise CompileLimitError(f"{what} reads {len(E.fluents(expr, 'state'))} state fluents after folding "
                                    f"non-fluents; its table would have {entries} entries (limit {max_entries}), "
                                    f"{reason}")
        splits += 1
        node = max(options, key=lambda a: (len(E.fluents(a, "state")), len(a.args)))
        expr = _replace(expr, node, _tree(node.op, node.args, owner, store, tabulate, actions))
    return expr


def _split_a_sum(expr: E.Expr, owner: str, store: Intermediates, tabulate: Tabulate, actions: np.ndarray,
                 max_entries: int) -> E.Expr | None:
    """``expr`` with its largest splittable sum (over operands that read different state variables) replaced by a
    chain of partial sums, or None if it has none."""
    sums = [node for node in _candidates(expr, ("+",))
            if len({E.fluents(a, "state") for a in node.args} - {()}) > 1]
    for node in sorted(sums, key=lambda a: (len(E.fluents(a, "state")), len(a.args)), reverse=True):
        chained = _sum_chain(node, owner, store, tabulate, actions, max_entries)
        if chained is not None:
            return _replace(expr, node, chained)
    return None


def _extract_a_condition(expr: E.Expr, owner: str, store: Intermediates, tabulate: Tabulate, actions: np.ndarray,
                         rows: dict[tuple[int, ...], int], limit: int) -> E.Expr | None:
    """``expr`` with its largest maximal deterministic boolean node (a junction, negation or comparison) that reads
    at least two state variables and whose own grid has at most ``limit`` entries replaced by one boolean
    intermediate; None if it has none (``expr`` itself is never replaced)."""
    cards = store.extended_cardinality
    found: list[E.Apply] = []
    stack = [expr]
    while stack:
        node = stack.pop()
        if (node is not expr and isinstance(node, E.Apply) and node.op in _CONDITIONS and not E.is_random(node)
                and len(E.fluents(node, "state")) > 1
                and grid_entries(node, actions, cards, 0, rows) <= limit):
            found.append(node)
        else:
            stack.extend(E.children(node))
    if not found:
        return None
    node = max(found, key=lambda a: (len(E.fluents(a, "state")), _value_count(a, cards)))
    return _replace(expr, node, store.fluent(node, owner, tabulate, actions))
