"""Stage 3, ``compile_mdp``: a ground task -> ``planner.mdp.FactoredMDP``.

Per next-state fluent: the parents are the state fluents its folded CPF reads; the CPT is tabulated over parents x
action classes (``planner.rddl.tables``), and parents the table ignores are pruned. The flat actions and the legality
factors of the state-dependent constraints come from ``planner.rddl.actions``; the reward is split into additive
terms (``planner.rddl.rewards``), each tabulated the same way; with ``CompileLimits``, the entries of all tables
together are checked before each table is built. The parent counts are kept in the metadata:
``max_parents_syntactic`` (what the CPFs mention before folding), ``max_parents_folded`` (after folding non-fluents)
and ``max_parents`` (after pruning).

A CPF or reward term whose table would be larger than the per-table limit (``MAX_TABLE_ENTRIES``, or the
``max_table_entries`` of ``compile_mdp``) is first split into deterministic intermediate variables
(``planner.rddl.decompose``); every other table is built exactly as without that step.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.mdp import FactoredMDP, Invariant, RewardTerm, Transition
from planner.rddl import expr as E
from planner.rddl.actions import legality
from planner.rddl.decompose import Intermediates, decompose
from planner.rddl.errors import RDDLError, UnsupportedFeatureError
from planner.rddl.ground import GroundTask
from planner.rddl.limits import CompileLimitError, CompileLimits
from planner.rddl.rewards import exclusive_pieces, split_reward
from planner.rddl.tables import MAX_TABLE_ENTRIES, Tabulated, grid_entries, tabulate


def _distribution_ok(expr: E.Expr) -> bool:
    """Random draws only where a CPF may hold them: at the top, in if-then-else branches, or in an if-then-else
    condition made of draws and deterministic parts by and / or / not (``E.is_random_condition``)."""
    if isinstance(expr, (E.Bernoulli, E.KronDelta)):
        return not E.is_random(expr.prob if isinstance(expr, E.Bernoulli) else expr.value)
    if isinstance(expr, E.Discrete):
        return not any(E.is_random(p) for p in expr.probs)
    if isinstance(expr, E.IfThenElse):
        cond_ok = E.is_random_condition(expr.cond)
        return cond_ok and _distribution_ok(expr.then) and _distribution_ok(expr.other)
    return E.is_random_condition(expr)


class _TableBudget:
    """The table entries a compilation may still evaluate (``CompileLimits.table_entries`` less the grids already
    tabulated)."""

    def __init__(self, limits: CompileLimits | None, instance: str) -> None:
        self.limits, self.instance, self.used = limits, instance, 0

    def tabulate(self, expr: E.Expr, actions: np.ndarray, what: str, **kwargs: Any) -> Tabulated:
        """``tables.tabulate`` refusing a table larger than what is left of the budget (or than the per-table cap)."""
        limit = None if self.limits is None else self.limits.table_entries
        left = MAX_TABLE_ENTRIES if limit is None else min(MAX_TABLE_ENTRIES, limit - self.used)
        try:
            tab = tabulate(expr, actions, what, max_entries=left, **kwargs)
        except CompileLimitError:
            if self.limits is None or limit is None or left == MAX_TABLE_ENTRIES:
                raise
            raise self.limits.exceeded("table_entries", f"the CPTs and reward tables of {self.instance} need more "
                                                        f"than {limit} entries (at {what})") from None
        self.used += tab.grid_entries
        return tab


@dataclass(frozen=True)
class Clipped:
    """A boolean CPF whose Bernoulli probability was outside [0, 1]: ``bad`` marks those entries of its table
    (shape: the cardinalities of ``parents``, then the action classes), ``error`` says where."""

    name: str
    parents: tuple[int, ...]
    bad: np.ndarray
    error: RDDLError


def unreachable_rows(clip: Clipped, invariants: tuple[Invariant, ...], clipped_vars: set[int]) -> bool:
    """Whether every parent assignment of ``clip.bad`` contradicts one of ``invariants`` (two members true, or, for
    an exactly-one group whose members are all parents, none), counting only groups with no member in
    ``clipped_vars`` (their proof must not rest on a clipped table)."""
    rows = np.unique(np.argwhere(clip.bad)[:, :-1], axis=0)
    position = {p: q for q, p in enumerate(clip.parents)}
    covered = np.zeros(len(rows), dtype=bool)
    for inv in invariants:
        if set(inv.members) & clipped_vars:
            continue
        columns = [position[m] for m in inv.members if m in position]
        if not columns:
            continue
        true = rows[:, columns].sum(axis=1)
        covered |= true >= 2
        if inv.kind == "exactly_one" and len(columns) == len(inv.members):
            covered |= true == 0
    return bool(covered.all())


def compile_transition(cpf: E.Expr, name: str, actions: np.ndarray, source: str | None = None,
                       budget: _TableBudget | None = None,
                       names: tuple[tuple[str, ...], tuple[str, ...]] | None = None,
                       cardinality: np.ndarray | None = None, values: tuple[str, ...] = (),
                       store: Intermediates | None = None,
                       max_table_entries: int = MAX_TABLE_ENTRIES,
                       clipped: list[Clipped] | None = None) -> tuple[Transition, int]:
    """The CPT of one fluent, and its number of parents before pruning; errors name ``source`` (and, with ``names``
    = (state names, action fluent names), the parent values and the action of a bad probability).

    ``cardinality``: ``(n_state,)`` of every state fluent (None: all boolean); ``values``: the value names of an
    enum-valued fluent (its CPF is then a distribution over them), ``()`` for a boolean one. With ``store``, a CPF
    whose table would exceed ``max_table_entries`` is first decomposed into intermediates added to ``store``
    (``cardinality`` is then ``store``'s extended one, and ``names`` must name the intermediates too). With
    ``clipped``, a finite Bernoulli probability outside [0, 1] is clipped to it and recorded there (``Clipped``),
    to be proved unreachable; without it, it is an error."""
    if not _distribution_ok(cpf):
        raise UnsupportedFeatureError("a random draw nested inside arithmetic or a condition", name, source)
    budget = budget or _TableBudget(None, name)
    n_folded = len(E.fluents(cpf, "state"))
    if store is not None:
        cpf = decompose(cpf, actions, f"the CPF of {name}", name, store, budget.tabulate, max_table_entries,
                        len(values))
        cardinality = store.extended_cardinality
        if names is not None:
            names = (names[0] + tuple(store.names), names[1])
    if values:
        return _enum_transition(cpf, name, actions, source, budget, names, cardinality, values)[0], n_folded
    tab = budget.tabulate(cpf, actions, f"the CPF of {name}", value=E.probability_true, cardinality=cardinality)
    p_true = tab.table
    bad = ~np.isfinite(p_true) | (p_true < 0.0) | (p_true > 1.0)
    if bad.any():
        error = RDDLError(f"the CPF of {name} gives a Bernoulli probability outside [0, 1] (range "
                          f"{np.nanmin(p_true):g} .. {np.nanmax(p_true):g}){_first_bad(tab, bad, actions, names)}",
                          source)
        if clipped is None or not np.all(np.isfinite(p_true)):
            raise error
        clipped.append(Clipped(name, tab.parents, bad, error))
        p_true = np.clip(p_true, 0.0, 1.0)
    table = np.stack([1.0 - p_true, p_true], axis=-1)
    return Transition(tab.parents, tab.action_class, table), n_folded


# Discrete probabilities may miss 1 by rounding in the RDDL text (chromatic_dice: 0.166666666 * 2 + 0.166666667 * 4);
# within this tolerance a row is renormalized, beyond it the CPF is an error.
DISCRETE_SUM_TOLERANCE = 1e-6


def _enum_transition(cpf: E.Expr, name: str, actions: np.ndarray, source: str | None, budget: _TableBudget,
                     names: tuple[tuple[str, ...], tuple[str, ...]] | None, cardinality: np.ndarray | None,
                     values: tuple[str, ...]) -> tuple[Transition, int]:
    """The CPT of an enum-valued fluent with the value names ``values``: a distribution over them per row."""
    k = len(values)
    tab = budget.tabulate(cpf, actions, f"the CPF of {name}", value=lambda e, env: E.distribution(e, env, k),
                          cardinality=cardinality, values=k)
    table = tab.table
    total = table.sum(axis=-1)
    bad = (~np.isfinite(table) | (table < 0.0) | (table > 1.0)).any(axis=-1)
    if bad.any():
        raise RDDLError(f"the CPF of {name} gives a Discrete probability outside [0, 1] (range {np.nanmin(table):g} "
                        f".. {np.nanmax(table):g}){_first_bad(tab, bad, actions, names, 'probabilities')}", source)
    bad = np.abs(total - 1.0) > DISCRETE_SUM_TOLERANCE
    if bad.any():
        raise RDDLError(f"the CPF of {name} gives Discrete probabilities that do not sum to 1 (sums "
                        f"{total.min():g} .. {total.max():g}){_first_bad(tab, bad, actions, names, 'probabilities')}",
                        source)
    return Transition(tab.parents, tab.action_class, table / total[..., None]), len(tab.folded_parents)


def _first_bad(tab: Tabulated, bad: np.ndarray, actions: np.ndarray,
               names: tuple[tuple[str, ...], tuple[str, ...]] | None, what: str = "p") -> str:
    """``; e.g. p = 1.06 where running(c1)=1, running(c2)=0 under reboot(c1)``: the first bad entry of ``tab``
    (``bad``: a mask over its parent and class axes)."""
    if names is None:
        return ""
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    state_names, action_names = names
    where = ", ".join(f"{state_names[p]}={v}" for p, v in zip(tab.parents, index[:-1], strict=True))
    action = actions[int(np.flatnonzero(tab.action_class == index[-1])[0])]
    label = "+".join(a for a, on in zip(action_names, action, strict=True) if on) or "noop"
    row = tab.table[index]
    shown = f"{row:g}" if np.ndim(row) == 0 else "[" + ", ".join(f"{x:g}" for x in row) + "]"
    return f"; e.g. {what} = {shown} where {where or 'in every state'} under {label} (unless such states are " \
           "unreachable)"


def compile_rewards(task: GroundTask, actions: np.ndarray, budget: _TableBudget | None = None,
                    store: Intermediates | None = None,
                    max_table_entries: int = MAX_TABLE_ENTRIES) -> tuple[RewardTerm, ...]:
    """The additive reward terms of ``task``, each over its state parents x action classes (with ``store``, a term
    whose table would exceed ``max_table_entries`` is decomposed first, as in ``compile_transition``)."""
    cardinality = task.cardinalities
    budget = budget or _TableBudget(None, task.instance)
    if E.is_random(task.reward):
        raise UnsupportedFeatureError("random draws in the reward", "reward", task.domain_file)
    terms = []
    exprs: list[E.Expr] = []
    rows: dict[tuple[int, ...], int] = {}
    for piece in split_reward(task.reward):  # a chain too large to tabulate: one term per branch, if they exclude
        too_large = store is not None and isinstance(piece.expr, E.IfThenElse) and grid_entries(
            piece.expr, actions, store.extended_cardinality, action_rows=rows) > max_table_entries
        exprs.extend((too_large and exclusive_pieces(piece.expr, actions)) or [piece.expr])
    for term in exprs:
        label = E.to_text(term, task.state_names + task.interm_names, task.action_names)
        if store is not None:
            term = decompose(term, actions, f"reward term {label[:80]}", "reward", store, budget.tabulate,
                             max_table_entries)
            cardinality = store.extended_cardinality
        tab = budget.tabulate(term, actions, f"reward term {label[:80]}", cardinality=cardinality)
        if not np.all(np.isfinite(tab.table)):
            raise RDDLError(f"reward term {label[:80]} of {task.instance} is not finite in some state",
                            task.domain_file)
        terms.append(RewardTerm(tab.parents, tab.action_class, tab.table, label=label))
    return tuple(terms)


def compile_mdp(task: GroundTask, limits: CompileLimits | None = None,
                max_table_entries: int = MAX_TABLE_ENTRIES) -> FactoredMDP:
    """Compile ``task`` (not modified) into a validated FactoredMDP without invariants; ``CompileLimitError`` when
    its tables would exceed ``limits.table_entries``. A table larger than ``max_table_entries`` is decomposed into
    intermediates (``planner.rddl.decompose``; a lower value than the default only to test the decomposition).
    Interm-fluents come first among the intermediates. A Bernoulli probability outside [0, 1] is clipped only where
    the invariants proved on the result rule its states out (``_check_unreachable``), else it is an error."""
    actions, factors = legality(task)
    budget = _TableBudget(limits, task.instance)
    transitions, folded = [], []
    cardinality = task.cardinalities
    store = Intermediates(len(task.state_names), np.asarray(cardinality, dtype=np.int64))
    for j, (name, cpf) in enumerate(zip(task.interm_names, task.interm_cpfs, strict=True)):
        # an interm-fluent's own CPF is tabulated whole (a decomposition would have to come before it in index order)
        transition, _ = compile_transition(cpf, name, actions, task.domain_file, budget,
                                           (task.state_names + tuple(store.names), task.action_names),
                                           store.extended_cardinality, task.interm_values[j])
        store.add(transition, name, "interm")
    clipped: list[Clipped] = []
    for i, (name, cpf) in enumerate(zip(task.state_names, task.cpfs, strict=True)):
        transition, n_folded = compile_transition(cpf, name, actions, task.domain_file, budget,
                                                  (task.state_names, task.action_names), cardinality,
                                                  task.value_names[i] if task.value_names else (), store,
                                                  max_table_entries, clipped)
        transitions.append(transition)
        folded.append(n_folded)
    metadata = {
        "domain_file": task.domain_file,
        "instance_file": task.instance_file,
        "max_parents_syntactic": str(max(task.syntactic_parents, default=0)),
        "max_parents_folded": str(max(folded, default=0)),
        "max_parents": str(max((len(t.parents) for t in transitions), default=0)),
    }
    if task.declared_invariants:
        metadata["declared_invariants"] = " ; ".join(task.declared_invariants)
    rewards = compile_rewards(task, actions, budget, store, max_table_entries)
    mdp = FactoredMDP(
        name=task.instance, domain=task.domain, state_names=task.state_names,
        cardinality=cardinality, action_fluents=task.action_names,
        actions=actions, transitions=tuple(transitions), rewards=rewards,
        init_state=np.asarray(task.init_state, dtype=np.int64), horizon=task.horizon, discount=task.discount,
        max_nondef_actions=task.max_nondef_actions, metadata=metadata, value_names=task.value_names,
        legality=factors, intermediates=tuple(store.transitions), intermediate_names=tuple(store.names),
        intermediate_kinds=tuple(store.kinds),
    ).validate()
    if clipped:
        mdp = dataclasses.replace(mdp, metadata={**metadata, "clipped": _check_unreachable(mdp, task, clipped)})
    return mdp


def _check_unreachable(mdp: FactoredMDP, task: GroundTask, clipped: list[Clipped]) -> str:
    """The clipped fluents and entries (``metadata["clipped"]``), when the invariants proved on ``mdp`` (from the
    initial state and the CPTs of their members, none of them clipped) make every clipped row unreachable; else the
    first one's error."""
    from planner.rddl.invariants import find_invariants

    invariants = find_invariants(mdp, task.declared_invariants)
    index = {name: i for i, name in enumerate(task.state_names)}
    clipped_vars = {index[c.name] for c in clipped}
    for clip in clipped:
        if not unreachable_rows(clip, invariants, clipped_vars):
            raise RDDLError(f"{clip.error.message}; no invariant proved from the initial state rules those states "
                            "out", clip.error.file, clip.error.line, clip.error.fragment)
    return " ; ".join(f"{c.name}: {int(c.bad.sum())} entries" for c in clipped)
