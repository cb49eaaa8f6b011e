"""The legal flat joint actions of a ground task.

Every joint action with at most ``max_nondef_actions`` true fluents that satisfies the state-action constraints
and the action preconditions.
Row 0 is noop; then actions are ordered by their number of true fluents, then lexicographically by fluent index.

The candidates are generated from the constraints, never by listing all 2^n joint actions (IPPC 2018 instances have
no ``max-nondef-actions`` line and bound concurrency by preconditions such as ``sum_{?c} take-course(?c) <= K``):
``possible_actions`` grows the sets of true fluents one fluent at a time, in the documented order, and drops a set
as soon as some constraint is false for it and for every set it can still grow into, whatever the state
(``planner.rddl.intervals``: the fluents it holds are 1, those before its last fluent that it does not hold are 0,
the later ones and every state fluent range over their values). A cardinality bound (``sum <= K`` over all or some of
the action fluents, weighted or not), a pairwise exclusion (``~(a ^ b)``, ``a => ~b``), a fluent that can never be
true (``a => false`` after folding) and the ``forall`` / ``exists`` forms of these prune in this way; so does the
state-independent part of a constraint that reads state fluents (manufacturer's ``sum of its actions <= sum_{?g}
have-factory(?g)`` allows at most as many actions as there are goods). ``legal_actions`` then filters the candidates
with every constraint that reads no state fluent exactly, as rddlsim does; each conjunct of a constraint that reads
the state becomes a legality factor (``planner.mdp.Legality``: a boolean table over the state fluents it reads x
the candidates), and a candidate that a factor forbids in every state is dropped.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from planner.mdp import Legality
from planner.rddl import expr as E
from planner.rddl.errors import RDDLError, UnsupportedFeatureError
from planner.rddl.ground import GroundConstraint, GroundTask
from planner.rddl.intervals import Interval, IntervalEnv, LinearEnv, bounds, surely_false
from planner.rddl.limits import CompileLimitError
from planner.rddl.tables import tabulate

MAX_CANDIDATES = 2_000_000
_CHUNK = 1 << 16  # growths of the sets tested together (arrays of this length per node of a constraint)
_SMALL = 10  # a conjunct reading at most this many action fluents is tried on all their assignments


@dataclass(frozen=True)
class _Test:
    """One conjunct of a constraint that reads action fluents: ``mentions[f]`` counts the action fluents < ``f`` it
    reads, shape (n + 1,), so a growth from last fluent ``i`` to ``j`` can change its value only if it reads one in
    (i, j]."""

    expr: E.Expr
    mentions: np.ndarray


class _TooMany(Exception):
    """More than ``MAX_CANDIDATES`` candidates; ``witness`` is a candidate with the most true fluents so far."""

    def __init__(self, witness: np.ndarray) -> None:
        super().__init__()
        self.witness = witness


def possible_actions(task: GroundTask) -> np.ndarray:
    """The candidate joint actions of ``task`` in the documented order: (N, n_action_fluents) bool, row 0 noop.

    Every set of at most ``max_nondef_actions`` true fluents that the constraints do not exclude in every state (see
    the module docstring): a superset of the legal actions of every state. ``RDDLError`` naming the cause when there
    would be more than ``MAX_CANDIDATES``.
    """
    n = len(task.action_names)
    limit = min(task.max_nondef_actions, n)
    cardinality = task.cardinalities
    tests, allowed = _tests(task.constraints, n, cardinality)
    levels = [np.zeros((1, 0), dtype=np.int64)]
    try:
        while len(levels) - 1 < limit and levels[-1].shape[0]:
            budget = MAX_CANDIDATES - sum(level.shape[0] for level in levels)
            levels.append(_grow(levels[-1], allowed, tests, cardinality, budget))
    except _TooMany as many:
        raise _too_many(task, many.witness) from None
    out = np.zeros((sum(level.shape[0] for level in levels), n), dtype=bool)
    row = 0
    for level in levels:
        rows = np.arange(row, row + level.shape[0])
        out[rows[:, None], level] = True
        row += level.shape[0]
    return out


def legal_actions(task: GroundTask) -> np.ndarray:
    """The flat actions of ``task`` (N_a, n_action_fluents) bool: the candidates every constraint that reads no state
    fluent allows and no state-dependent one forbids in every state; row 0 is noop when noop is among them (see
    ``legality``)."""
    return legality(task)[0]


def legality(task: GroundTask) -> tuple[np.ndarray, tuple[Legality, ...]]:
    """The flat actions of ``task`` and the legality factors of its state-dependent constraints over them.

    The actions: (N_a, n_action_fluents) bool, in the documented order. The factors: one per conjunct (a ``forall``
    is one per object) of a constraint that reads state fluents and action fluents, over the state fluents it reads
    after folding, each table pruned of the fluents it does not depend on. A constraint that folded to false (it reads
    only non-fluents) is an ``RDDLError`` naming it; random draws in a constraint are an ``UnsupportedFeatureError``;
    no legal action at all is an ``RDDLError``. A conjunct that reads state fluents but no action fluent constrains
    the states, not the actions, and is no factor.
    """
    candidates = possible_actions(task)
    legal = np.ones(candidates.shape[0], dtype=bool)
    dependent: list[tuple[GroundConstraint, E.Expr]] = []
    for constraint in task.constraints:
        expr = constraint.expr
        if isinstance(expr, E.Const):
            if not bool(expr.value):
                raise RDDLError(f"{constraint.block} statement violated by the instance's non-fluents: "
                                f"{constraint.label}")
            continue
        if E.is_random(expr):
            raise _unsupported(f"random draws in {constraint.block}", task, constraint.label)
        if E.fluents(expr, "state"):
            dependent += [(constraint, part) for part in _conjuncts(expr)
                          if E.fluents(part, "state") and E.fluents(part, "action")]
            legal &= _always_true_parts(expr, candidates)
            continue
        value = E.evaluate(expr, lambda f: candidates[:, f.index])
        legal &= np.broadcast_to(np.asarray(value) != 0, legal.shape)
    factors = _factors(task, dependent, candidates[legal])
    if factors:
        somewhere = np.ones(int(legal.sum()), dtype=bool)
        for factor in factors:
            anywhere = np.asarray(factor.table.reshape(-1, factor.table.shape[-1]).any(axis=0))  # (n_classes,)
            somewhere &= anywhere[factor.action_class]
        if not somewhere.all():
            legal[np.flatnonzero(legal)[~somewhere]] = False
            factors = _factors(task, dependent, candidates[legal])
    if not legal.any():
        raise RDDLError(f"the state-action constraints / action preconditions of {task.domain} allow no action in "
                        "any state", task.domain_file)
    return candidates[legal], factors


def _conjuncts(expr: E.Expr) -> list[E.Expr]:
    """The conjuncts of ``expr``, nested ``and``s flattened."""
    if isinstance(expr, E.Apply) and expr.op == "and":
        return [part for arg in expr.args for part in _conjuncts(arg)]
    return [expr]


def _always_true_parts(expr: E.Expr, candidates: np.ndarray) -> np.ndarray:
    """The candidates (N,) bool that the conjuncts of ``expr`` reading no state fluent allow."""
    ok = np.ones(candidates.shape[0], dtype=bool)
    for part in _conjuncts(expr):
        if not E.fluents(part, "state"):
            ok &= np.broadcast_to(np.asarray(E.evaluate(part, lambda f: candidates[:, f.index])) != 0, ok.shape)
    return ok


def _factors(task: GroundTask, dependent: list[tuple[GroundConstraint, E.Expr]],
             actions: np.ndarray) -> tuple[Legality, ...]:
    """One legality factor per state-dependent conjunct over ``actions`` (N_a, n_af); a conjunct true for every state
    and action gives none."""
    out = []
    for constraint, part in dependent:
        text = E.to_text(part, task.state_names, task.action_names)
        try:
            tab = tabulate(part, actions, f"the legality factor {text[:80]}",
                           value=lambda e, env: np.asarray(E.evaluate(e, env)) != 0, cardinality=task.cardinalities)
        except CompileLimitError as exc:
            located = _located(exc.message, constraint.label, task.domain_file)
            raise CompileLimitError(located.message, located.file, located.line, located.fragment) from None
        table = tab.table != 0
        if not table.all():
            label = constraint.label if len(text) > 200 else f"{constraint.label} [{text}]"
            out.append(Legality(tab.parents, tab.action_class, table, label))
    return tuple(out)


def _tests(constraints: tuple[GroundConstraint, ...], n: int,
           cardinality: np.ndarray) -> tuple[list[_Test], np.ndarray]:
    """The conjuncts of the deterministic constraints that read action fluents (a ``forall`` is one per object) and
    can exclude a set, and which fluents can be true at all: (n,) bool. A conjunct that reads at most ``_SMALL``
    action fluents is kept only if some assignment of them makes it false in every state (``a => running(c)`` never
    is); one that reads a single fluent and is false whenever it is true (``~a``) forbids that fluent."""
    tests = []
    allowed = np.ones(n, dtype=bool)
    for constraint in constraints:
        expr = constraint.expr
        if E.is_random(expr):
            continue
        for part in expr.args if isinstance(expr, E.Apply) and expr.op == "and" else (expr,):
            read = E.fluents(part, "action")
            excluding = _excluding(part, read, cardinality) if read and len(read) <= _SMALL else None
            if len(read) == 1 and excluding is not None:
                allowed[read[0]] &= not excluding[1]
            elif read and (excluding is None or excluding.any()):
                mentioned = np.zeros(n, dtype=np.int64)
                mentioned[list(read)] = 1
                tests.append(_Test(part, np.concatenate([[0], np.cumsum(mentioned)])))
    return tests, allowed


def _excluding(expr: E.Expr, read: tuple[int, ...], cardinality: np.ndarray) -> np.ndarray:
    """Which 0/1 assignments of the action fluents ``read`` make ``expr`` false whatever the state: (2^m,) bool,
    assignment ``i`` setting ``read[k]`` to bit ``k`` of ``i``."""
    points = (np.arange(2 ** len(read))[:, None] >> np.arange(len(read))) & 1  # (2^m, m)
    column = {f: points[:, k].astype(np.float64) for k, f in enumerate(read)}

    def env(fluent: E.Fluent) -> Interval:
        if fluent.kind == "state":
            return np.asarray(0.0), np.asarray(cardinality[fluent.index] - 1.0)
        return column[fluent.index], column[fluent.index]

    return np.broadcast_to(surely_false(bounds(expr, env)), (points.shape[0],))


def _grow(level: np.ndarray, allowed: np.ndarray, tests: list[_Test], cardinality: np.ndarray,
          budget: int) -> np.ndarray:
    """The sets of k + 1 true fluents grown from the sets ``level`` ((N, k) fluent indices, increasing in each row,
    rows in lexicographic order) by one later ``allowed`` fluent and not excluded by ``tests``: (N', k + 1),
    lexicographic. ``_TooMany`` when there are more than ``budget``."""
    n = allowed.shape[0]
    last = level[:, -1] if level.shape[1] else np.full(level.shape[0], -1, dtype=np.int64)
    growths = n - 1 - last
    upto = np.cumsum(growths)
    kept: list[np.ndarray] = []
    found = 0
    start = 0
    while start < level.shape[0]:
        done = upto[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(upto, done + _CHUNK, side="right")))
        parent = np.repeat(np.arange(start, stop), growths[start:stop])
        first = np.cumsum(growths[start:stop]) - growths[start:stop]
        new = last[parent] + 1 + np.arange(parent.shape[0]) - np.repeat(first, growths[start:stop])
        usable = allowed[new]
        keep = usable.copy()
        keep[usable] = _not_excluded(level[start:stop], (parent - start)[usable], new[usable], last[parent][usable],
                                     n, tests, cardinality)
        grown = np.concatenate([level[parent[keep]], new[keep, None]], axis=1)
        found += grown.shape[0]
        if found > budget:
            raise _TooMany((kept[0] if kept else grown)[0])
        kept.append(grown)
        start = stop
    return np.concatenate(kept) if kept else np.zeros((0, level.shape[1] + 1), dtype=np.int64)


def _not_excluded(sets: np.ndarray, parent: np.ndarray, new: np.ndarray, last: np.ndarray, n: int,
                  tests: list[_Test], cardinality: np.ndarray) -> np.ndarray:
    """Which growths (set ``sets[parent[g]]`` plus fluent ``new[g]`` > ``last[g]``, its set's last fluent; (G,)
    arrays) no test excludes: (G,) bool. A test is evaluated only on the growths that change a fluent it reads."""
    keep = np.ones(parent.shape[0], dtype=bool)
    if not tests:
        return keep
    held = np.zeros((n, sets.shape[0]), dtype=bool)  # held[f, p]: set p holds fluent f
    held[sets, np.arange(sets.shape[0])[:, None]] = True
    for test in tests:
        rows = np.flatnonzero(keep & (test.mentions[new + 1] > test.mentions[last + 1]))
        if rows.shape[0]:
            env, linear = _growth_env(held, parent[rows], new[rows], cardinality)
            keep[rows[np.broadcast_to(surely_false(bounds(test.expr, env, linear)), rows.shape)]] = False
    return keep


def _growth_env(held: np.ndarray, parent: np.ndarray, new: np.ndarray,
                cardinality: np.ndarray) -> tuple[IntervalEnv, LinearEnv]:
    """The ranges of the fluents for growths (``held[:, parent]`` plus ``new``): an action fluent of the set is 1,
    one before ``new`` outside it 0, one after ``new`` 0 or 1; a state fluent any of its values. The second function
    bounds a weighted sum of action fluents: the weights of the set's fluents, plus those of the later fluents of one
    sign."""

    def env(fluent: E.Fluent) -> Interval:
        if fluent.kind == "state":
            return np.asarray(0.0), np.asarray(cardinality[fluent.index] - 1.0)
        f = fluent.index
        chosen = (new == f) | held[f, parent]
        return chosen.astype(np.float64), (chosen | (new < f)).astype(np.float64)

    def linear(indices: np.ndarray, weights: np.ndarray) -> Interval:
        w = np.zeros(held.shape[0])
        np.add.at(w, indices, weights)
        later_up = np.concatenate([np.cumsum(np.maximum(w, 0.0)[::-1])[::-1], [0.0]])  # (n + 1,)
        later_down = np.concatenate([np.cumsum(np.minimum(w, 0.0)[::-1])[::-1], [0.0]])
        read = np.unique(indices)
        load = (w[read] @ held[read].astype(np.float64))[parent] + w[new]
        return load + later_down[new + 1], load + later_up[new + 1]

    return env, linear


def _too_many(task: GroundTask, witness: np.ndarray) -> RDDLError:
    """The error for more than ``MAX_CANDIDATES`` candidates, ``witness`` being one with the most true fluents: names
    the bound to lower, or the constraints whose bounds depend on the state, located at the first of those."""
    n, k = len(task.action_names), witness.shape[0]
    names = [task.action_names[f] for f in witness]
    shown = ", ".join(names[:6]) + (", ..." if k > 6 else "")
    message = (f"more than {MAX_CANDIDATES} candidate joint actions: the constraints let {k} of the {n} action "
               f"fluents be true together ({shown})")
    if task.max_nondef_declared:
        total = sum(math.comb(n, j) for j in range(min(task.max_nondef_actions, n) + 1))
        return RDDLError(f"{message}; {total} joint actions have at most {task.max_nondef_actions} true; the limit "
                         f"is {MAX_CANDIDATES} (lower max-nondef-actions)")
    message += (f" in some state; the limit is {MAX_CANDIDATES} (the instance does not bound concurrency with "
                "max-nondef-actions, and its state-action constraints / action preconditions do not bound it below "
                f"{k} true fluents")
    reading = {int(f) for f in witness}
    dependent = [c for c in task.constraints
                 if E.fluents(c.expr, "state") and reading & set(E.fluents(c.expr, "action"))]
    if dependent:
        message += "; the one shown reads the state, which the candidates cannot know)"
        return _located(message, dependent[0].label, task.domain_file)
    return _located(message + ")", task.instance_label, task.instance_file)


def _located(message: str, label: str, file: str) -> RDDLError:
    """An ``RDDLError`` located at ``label`` (``file:line: text``), else in ``file``."""
    located = re.fullmatch(r"(?s)(.*):(\d+): (.*)", label)
    if located is None:
        return RDDLError(message, file)
    return RDDLError(message, located.group(1), int(located.group(2)), located.group(3))


def _unsupported(feature: str, task: GroundTask, label: str) -> UnsupportedFeatureError:
    """``feature`` of the constraint ``label`` (``file:line: text``), located at its line."""
    located = re.fullmatch(r"(?s)(.*):(\d+): (.*)", label)
    if located is None:
        return UnsupportedFeatureError(feature, task.domain, task.domain_file)
    return UnsupportedFeatureError(feature, task.domain, located.group(1), int(located.group(2)), located.group(3))
