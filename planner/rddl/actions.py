"""The legal flat joint actions of a ground task.

Every joint action with at most ``max_nondef_actions`` true fluents that satisfies the state-action constraints
and the action preconditions.
Row 0 is noop; then actions are ordered by their number of true fluents, then lexicographically by fluent index.
"""

from __future__ import annotations

import itertools
import math
import re

import numpy as np

from planner.rddl import expr as E
from planner.rddl.errors import RDDLError, UnsupportedFeatureError
from planner.rddl.ground import GroundTask

MAX_CANDIDATES = 2_000_000


def candidate_actions(n_fluents: int, max_true: int, bounded: bool = True) -> np.ndarray:
    """All joint actions with at most ``max_true`` of ``n_fluents`` true, in the documented order: (N, n) bool.

    ``bounded``: ``max_true`` comes from the instance's ``max-nondef-actions`` line (the limit's message then says to
    lower it; otherwise it names the real cause: candidates enumerated before the constraints filter them)."""
    max_true = min(max_true, n_fluents)
    count = sum(math.comb(n_fluents, k) for k in range(max_true + 1))
    if count > MAX_CANDIDATES:
        hint = ("lower max-nondef-actions" if bounded else
                "the instance does not bound concurrency with max-nondef-actions, and this compiler enumerates "
                "every joint action before its constraints filter them")
        raise RDDLError(f"{count} joint actions with at most {max_true} of {n_fluents} action fluents true; "
                        f"the limit is {MAX_CANDIDATES} ({hint})")
    out = np.zeros((count, n_fluents), dtype=bool)
    row = 1
    for k in range(1, max_true + 1):
        combos = np.array(list(itertools.combinations(range(n_fluents), k)), dtype=np.int64).reshape(-1, k)
        rows = np.arange(row, row + combos.shape[0])
        out[rows[:, None], combos] = True
        row += combos.shape[0]
    return out


def legal_actions(task: GroundTask) -> np.ndarray:
    """The legal flat actions of ``task``: (N_a, n_action_fluents) bool, row 0 noop.

    A constraint that folded to false (it reads only non-fluents) is an ``RDDLError`` naming it; one that reads
    state fluents is an ``UnsupportedFeatureError``.
    """
    candidates = candidate_actions(len(task.action_names), task.max_nondef_actions, task.max_nondef_declared)
    legal = np.ones(candidates.shape[0], dtype=bool)
    for constraint in task.constraints:
        expr = constraint.expr
        if isinstance(expr, E.Const):
            if not bool(expr.value):
                raise RDDLError(f"{constraint.block} statement violated by the instance's non-fluents: "
                                f"{constraint.label}")
            continue
        if E.fluents(expr, "state"):
            raise _unsupported(f"state-dependent {constraint.block}", task, constraint.label)
        if E.is_random(expr):
            raise _unsupported(f"random draws in {constraint.block}", task, constraint.label)
        value = E.evaluate(expr, lambda f: candidates[:, f.index])
        legal &= np.broadcast_to(np.asarray(value) != 0, legal.shape)
    if not legal[0]:
        raise RDDLError(f"the state-action constraints / action preconditions of {task.domain} forbid noop, "
                        "which this compiler requires to be legal")
    return candidates[legal]


def _unsupported(feature: str, task: GroundTask, label: str) -> UnsupportedFeatureError:
    """``feature`` of the constraint ``label`` (``file:line: text``), located at its line."""
    located = re.fullmatch(r"(?s)(.*):(\d+): (.*)", label)
    if located is None:
        return UnsupportedFeatureError(feature, task.domain, task.domain_file)
    return UnsupportedFeatureError(feature, task.domain, located.group(1), int(located.group(2)), located.group(3))
