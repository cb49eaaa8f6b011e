"""Interval evaluation of ground expressions: the range of values an expression can take when some of its fluents
are known only to lie in ranges.

``bounds(expr, env)`` gives ``(lo, hi)`` with lo <= value <= hi for every assignment of the fluents within the ranges
``env(fluent)`` gives (arrays that broadcast together, as in ``expr.evaluate``). The result is sound, not tight: an
operator whose range is not worked out here (``/``, the numeric functions) is ``[-inf, inf]`` unless its arguments
are points. A truth value is the range of a number, true where the number is non-zero: an ``and`` is surely true
when every operand is, surely false when one operand is; a comparison is surely true or surely false when the two
ranges do not overlap in the way it asks. Random draws (Bernoulli, KronDelta, Discrete) are not evaluated: callers
leave out expressions that hold them (``expr.is_random``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from planner.rddl import expr as E

Interval = tuple[np.ndarray, np.ndarray]
IntervalEnv = Callable[[E.Fluent], Interval]
# the range of sum_k weights[k] * action fluent indices[k]: (indices (m,), weights (m,)) -> Interval
LinearEnv = Callable[[np.ndarray, np.ndarray], Interval]
_INF = np.float64(np.inf)


def bounds(expr: E.Expr, env: IntervalEnv, linear: LinearEnv | None = None) -> Interval:
    """``(lo, hi)`` float arrays bounding the value of the deterministic ``expr`` under ``env``. ``linear``, if
    given, bounds the terms ``c * a`` / ``a`` (action fluents) of every sum with two or more of them at once (tighter
    and faster than term by term when it knows how the fluents are tied)."""
    memo: dict[int, Interval] = {}

    def walk(node: E.Expr) -> Interval:
        key = id(node)
        if key not in memo:
            if linear is not None and isinstance(node, E.Apply) and node.op == "+":
                memo[key] = _sum(node, walk, linear)
            else:
                memo[key] = _node(node, walk, env)
        return memo[key]

    return walk(expr)


def _sum(node: E.Apply, walk: Callable[[E.Expr], Interval], linear: LinearEnv) -> Interval:
    """A sum whose action-fluent terms (``a``, ``c * a``) are bounded together by ``linear``, the rest by ``walk``."""
    indices, weights, rest = [], [], []
    for arg in node.args:
        if isinstance(arg, E.Fluent) and arg.kind == "action":
            indices.append(arg.index)
            weights.append(1.0)
        elif (isinstance(arg, E.Apply) and arg.op == "*" and len(arg.args) == 2 and isinstance(arg.args[0], E.Const)
              and isinstance(arg.args[1], E.Fluent) and arg.args[1].kind == "action"):
            indices.append(arg.args[1].index)
            weights.append(float(arg.args[0].value))
        else:
            rest.append(arg)
    if len(indices) < 2:
        return _apply("+", [walk(a) for a in node.args])
    parts = [linear(np.asarray(indices, dtype=np.int64), np.asarray(weights)), *(walk(a) for a in rest)]
    return _apply("+", parts)


def surely_false(value: Interval) -> np.ndarray:
    """Where the truth value of ``value`` is false for every assignment (lo = hi = 0): bool array."""
    lo, hi = value
    return (np.asarray(lo) == 0) & (np.asarray(hi) == 0)


def _truth(value: Interval) -> Interval:
    """The range of the truth value (0/1) of a number in ``value``."""
    lo, hi = (np.asarray(v, dtype=np.float64) for v in value)
    surely = (lo > 0) | (hi < 0)
    possibly = ~((lo == 0) & (hi == 0))
    return surely.astype(np.float64), possibly.astype(np.float64)


def _point(value: bool | float | int) -> Interval:
    v = np.asarray(value, dtype=np.float64)
    return v, v


def _node(node: E.Expr, walk: Callable[[E.Expr], Interval], env: IntervalEnv) -> Interval:
    if isinstance(node, E.Const):
        return _point(node.value)
    if isinstance(node, E.EnumConst):
        return _point(node.index)
    if isinstance(node, E.Fluent):
        lo, hi = env(node)
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if isinstance(node, E.IfThenElse):
        c_lo, c_hi = _truth(walk(node.cond))
        (t_lo, t_hi), (o_lo, o_hi) = walk(node.then), walk(node.other)
        lo = np.where(c_lo > 0, t_lo, np.where(c_hi == 0, o_lo, np.minimum(t_lo, o_lo)))
        hi = np.where(c_lo > 0, t_hi, np.where(c_hi == 0, o_hi, np.maximum(t_hi, o_hi)))
        return lo, hi
    if not isinstance(node, E.Apply):
        raise E.RandomNestingError("a random draw (Bernoulli/KronDelta/Discrete) has no interval")
    args = [walk(a) for a in node.args]
    return _apply(node.op, args)


def _apply(op: str, args: list[Interval]) -> Interval:
    if op in ("and", "or"):
        truths = [_truth(a) for a in args]
        pick = np.minimum if op == "and" else np.maximum
        return (functools.reduce(pick, [t[0] for t in truths]), functools.reduce(pick, [t[1] for t in truths]))
    if op == "not":
        lo, hi = _truth(args[0])
        return 1.0 - hi, 1.0 - lo
    if op == "<=>":
        (a_lo, a_hi), (b_lo, b_hi) = _truth(args[0]), _truth(args[1])
        known = (a_lo == a_hi) & (b_lo == b_hi)
        same = (known & (a_lo == b_lo)).astype(np.float64)
        return same, np.where(known, same, 1.0)
    if op == "+":
        return functools.reduce(np.add, [a[0] for a in args]), functools.reduce(np.add, [a[1] for a in args])
    if op == "neg":
        return -args[0][1], -args[0][0]
    if op == "*":
        return functools.reduce(_times, args)
    if op == "min":
        return (functools.reduce(np.minimum, [a[0] for a in args]), functools.reduce(np.minimum, [a[1] for a in args]))
    if op == "max":
        return (functools.reduce(np.maximum, [a[0] for a in args]), functools.reduce(np.maximum, [a[1] for a in args]))
    if op in ("<", "<=", ">", ">=", "==", "~="):
        return _compare(op, args[0], args[1])
    return _pointwise(op, args)


def _times(a: Interval, b: Interval) -> Interval:
    """The range of a product: the extremes of the four corner products (0 * inf counts 0: a factor known to be 0)."""
    with np.errstate(invalid="ignore"):
        corners = [np.nan_to_num(x * y, nan=0.0, posinf=_INF, neginf=-_INF) for x in a for y in b]
    return functools.reduce(np.minimum, corners), functools.reduce(np.maximum, corners)


def _compare(op: str, a: Interval, b: Interval) -> Interval:
    (a_lo, a_hi), (b_lo, b_hi) = a, b
    if op in (">", ">="):
        (a_lo, a_hi), (b_lo, b_hi) = b, a
        op = "<" if op == ">" else "<="
    if op == "<":
        surely, never = a_hi < b_lo, a_lo >= b_hi
    elif op == "<=":
        surely, never = a_hi <= b_lo, a_lo > b_hi
    else:
        equal = (a_lo == a_hi) & (b_lo == b_hi) & (a_lo == b_lo)
        apart = (a_hi < b_lo) | (b_hi < a_lo)
        surely, never = (equal, apart) if op == "==" else (apart, equal)
    surely, never = np.asarray(surely), np.asarray(never)
    return surely.astype(np.float64), (~never).astype(np.float64)


def _pointwise(op: str, args: list[Interval]) -> Interval:
    """``/`` and the numeric functions: exact where every argument is a point, ``[-inf, inf]`` elsewhere."""
    point = functools.reduce(np.logical_and, [np.asarray(lo == hi) for lo, hi in args])
    with np.errstate(all="ignore"):
        if op == "/":
            value = np.asarray(args[0][0] / args[1][0], dtype=np.float64)
        else:
            value = np.asarray(E.FUNCTIONS[op][1](*(lo for lo, _ in args)), dtype=np.float64)
    return np.where(point, value, -_INF), np.where(point, value, _INF)
