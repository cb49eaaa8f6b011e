"""Ground expressions: the intermediate representation between the grounder and the table compiler.

A ground expression mentions only constants, ground state fluents and ground action fluents (by index); every
quantifier, aggregation and non-fluent has been expanded or folded. A state fluent evaluates to its value index: 0/1
for a boolean, the position of its value in the declaration of its enum (or object) type otherwise; an enum or object
constant is an ``EnumConst`` holding that index, so ``==`` / ``~=`` compare indices (the grounder checks that both
sides have the same type). The constructors ``apply``, ``if_then_else``,
``bernoulli`` and ``kron_delta`` simplify as they build (constant folding, flattening, short circuits), so parent
sets are the fluents the value can really depend on.

``evaluate`` computes an expression with numpy broadcasting over arrays of fluent values; ``probability_true``
computes P(value = true) of a boolean CPF expression (Bernoulli / KronDelta leaves under if-then-else), and
``distribution`` the probabilities of the k values of an enum-valued one (Discrete / KronDelta / deterministic
leaves). An if-then-else whose condition draws (a ``Bernoulli(p)``, or and / or / not over draws and deterministic
parts, each draw its own: ``condition_probability``) mixes its branches with weights p and 1 - p, p the probability
of the condition; a boolean CPF may be such a condition itself.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from planner.rddl.errors import RDDLError

FluentKind = Literal["state", "action"]


@dataclass(frozen=True, slots=True)
class Const:
    """A constant: ``bool`` or ``float``."""

    value: bool | float


@dataclass(frozen=True, slots=True)
class Fluent:
    """Ground fluent ``index`` of ``kind`` ("state" or "action")."""

    kind: FluentKind
    index: int


@dataclass(frozen=True, slots=True)
class Apply:
    """Operator ``op`` on ``args``; ``op`` is one of ``OPERATORS``."""

    op: str
    args: tuple[Expr, ...]


@dataclass(frozen=True, slots=True)
class IfThenElse:
    cond: Expr
    then: Expr
    other: Expr


@dataclass(frozen=True, slots=True)
class Bernoulli:
    prob: Expr


@dataclass(frozen=True, slots=True)
class KronDelta:
    value: Expr


@dataclass(frozen=True, slots=True)
class EnumConst:
    """Value ``index`` of the enum (or object) type ``type``, written ``name`` (``@east``, ``c1``)."""

    index: int
    name: str
    type: str


@dataclass(frozen=True, slots=True)
class Discrete:
    """``Discrete(type, ...)``: ``probs[v]`` is the probability of value ``v`` of enum type ``type`` (values the RDDL
    does not list have probability 0)."""

    type: str
    probs: tuple[Expr, ...]


Expr = Const | Fluent | Apply | IfThenElse | Bernoulli | KronDelta | EnumConst | Discrete

TRUE, FALSE, ZERO = Const(True), Const(False), Const(0.0)
_RELATIONAL = {"==": np.equal, "~=": np.not_equal, "<": np.less, "<=": np.less_equal, ">": np.greater,
               ">=": np.greater_equal}
_ARITHMETIC = {"+": np.add, "*": np.multiply, "-": np.subtract, "/": np.divide}

# RDDL's numeric functions ``name[args]`` (rddlsim / pyRDDLGym semantics); name -> (arity, numpy implementation)
FUNCTIONS: dict[str, tuple[int, Callable[..., np.ndarray]]] = {
    "abs": (1, np.abs), "sgn": (1, np.sign), "round": (1, np.round), "floor": (1, np.floor), "ceil": (1, np.ceil),
    "cos": (1, np.cos), "sin": (1, np.sin), "tan": (1, np.tan), "acos": (1, np.arccos), "asin": (1, np.arcsin),
    "atan": (1, np.arctan), "cosh": (1, np.cosh), "sinh": (1, np.sinh), "tanh": (1, np.tanh), "exp": (1, np.exp),
    "ln": (1, np.log), "sqrt": (1, np.sqrt),
    "div": (2, np.floor_divide), "mod": (2, np.mod), "fmod": (2, np.fmod), "pow": (2, np.power),
    "log": (2, lambda x, y: np.log(x) / np.log(y)), "hypot": (2, np.hypot),
}
BOOLEAN_OPS = ("and", "or", "not", "<=>")
OPERATORS = ("+", "*", "neg", "/", "min", "max", *BOOLEAN_OPS, *_RELATIONAL, *FUNCTIONS)


class RandomNestingError(RDDLError):
    """A Bernoulli / KronDelta occurs inside arithmetic, a comparison or a condition."""


def is_const(expr: Expr) -> bool:
    return isinstance(expr, Const)


def truth(value: bool | float) -> bool:
    return bool(value)


def number(value: bool | float) -> float:
    return float(value)


# ------------------------------------------------------------------------------------------- constructors
def apply(op: str, args: tuple[Expr, ...] | list[Expr]) -> Expr:
    """Build ``op(args)`` with constant folding and flattening (``-`` is built as ``+`` and ``neg``)."""
    args = tuple(args)
    if op in ("and", "or"):
        return _junction(op, args)
    if op == "not":
        (arg,) = args
        if isinstance(arg, Const):
            return Const(not truth(arg.value))
        if isinstance(arg, Apply) and arg.op == "not":
            return arg.args[0]
        return Apply("not", (arg,))
    if op == "=>":
        return _junction("or", (apply("not", (args[0],)), args[1]))
    if op == "+":
        return _sum(args)
    if op == "-":
        if len(args) == 1:
            return apply("neg", args)
        return _sum((args[0], apply("neg", (args[1],))))
    if op == "neg":
        (arg,) = args
        if isinstance(arg, Const):
            return Const(-number(arg.value))
        if isinstance(arg, Apply) and arg.op == "neg":
            return arg.args[0]
        if isinstance(arg, Apply) and arg.op == "+":
            return _sum(tuple(apply("neg", (a,)) for a in arg.args))
        if isinstance(arg, Apply) and arg.op == "*" and isinstance(arg.args[0], Const):
            return _product((Const(-number(arg.args[0].value)), *arg.args[1:]))
        return Apply("neg", (arg,))
    if op == "*":
        return _product(args)
    if op == "/":
        num, den = args
        if isinstance(num, Const) and isinstance(den, Const):
            with np.errstate(divide="ignore", invalid="ignore"):
                return Const(float(np.divide(number(num.value), number(den.value))))
        if isinstance(den, Const) and number(den.value) == 1.0:
            return num
        return Apply("/", (num, den))
    if op in ("min", "max"):
        consts = [a for a in args if isinstance(a, Const)]
        if len(consts) == len(args):
            values = [number(a.value) for a in consts]
            return Const(min(values) if op == "min" else max(values))
        return Apply(op, args)
    if op == "<=>":
        a, b = args
        if isinstance(a, Const) and isinstance(b, Const):
            return Const(truth(a.value) == truth(b.value))
        return Apply("<=>", (a, b))
    if op in _RELATIONAL:
        a, b = args
        if isinstance(a, EnumConst) and isinstance(b, EnumConst):
            return Const(bool(_RELATIONAL[op](a.index, b.index)))
        if isinstance(a, Const) and isinstance(b, Const):
            return Const(bool(_RELATIONAL[op](number(a.value), number(b.value))))
        return Apply(op, (a, b))
    if op in FUNCTIONS:
        if all(isinstance(a, Const) for a in args):
            with np.errstate(all="ignore"):
                return Const(float(FUNCTIONS[op][1](*(np.float64(number(a.value)) for a in args))))  # type: ignore
        return Apply(op, args)
    raise ValueError(f"unknown operator {op!r}")


def _junction(op: str, args: tuple[Expr, ...]) -> Expr:
    absorbing = op == "or"  # the value that decides an or (true) / an and (false)
    out: list[Expr] = []
    seen: set[Expr] = set()
    for arg in args:
        parts = arg.args if isinstance(arg, Apply) and arg.op == op else (arg,)
        for part in parts:
            if isinstance(part, Const):
                if truth(part.value) == absorbing:
                    return Const(absorbing)
                continue
            if is_random(part):  # each random draw is its own draw: two equal ones are not one
                out.append(part)
            elif part not in seen:
                seen.add(part)
                out.append(part)
    if not out:
        return Const(not absorbing)
    return out[0] if len(out) == 1 else Apply(op, tuple(out))


def _sum(args: tuple[Expr, ...]) -> Expr:
    total = 0.0
    out: list[Expr] = []
    for arg in args:
        for part in (arg.args if isinstance(arg, Apply) and arg.op == "+" else (arg,)):
            if isinstance(part, Const):
                total += number(part.value)
            else:
                out.append(part)
    if total != 0.0 or not out:
        out.append(Const(total))
    return out[0] if len(out) == 1 else Apply("+", tuple(out))


def _product(args: tuple[Expr, ...]) -> Expr:
    factor = 1.0
    out: list[Expr] = []
    for arg in args:
        for part in (arg.args if isinstance(arg, Apply) and arg.op == "*" else (arg,)):
            if isinstance(part, Const):
                factor *= number(part.value)
            else:
                out.append(part)
    if factor == 0.0 or not out:
        return Const(factor)
    if factor != 1.0:
        out.insert(0, Const(factor))
    return out[0] if len(out) == 1 else Apply("*", tuple(out))


def if_then_else(cond: Expr, then: Expr, other: Expr) -> Expr:
    """``if cond then then else other``, folded when the condition is constant or both branches agree."""
    if isinstance(cond, Const):
        return then if truth(cond.value) else other
    if then == other:
        return then
    return IfThenElse(cond, then, other)


def bernoulli(prob: Expr) -> Expr:
    """``Bernoulli(prob)``; a constant 0 or 1 becomes the equivalent ``KronDelta``."""
    if isinstance(prob, Const) and number(prob.value) in (0.0, 1.0):
        return KronDelta(Const(number(prob.value) == 1.0))
    return Bernoulli(prob)


def kron_delta(value: Expr) -> Expr:
    return KronDelta(value)


# ---------------------------------------------------------------------------------------------- queries
def children(node: Expr) -> tuple[Expr, ...]:
    """The direct sub-expressions of ``node`` (none for a constant or a fluent)."""
    if isinstance(node, Apply):
        return node.args
    if isinstance(node, IfThenElse):
        return node.cond, node.then, node.other
    if isinstance(node, Bernoulli):
        return (node.prob,)
    if isinstance(node, KronDelta):
        return (node.value,)
    if isinstance(node, Discrete):
        return node.probs
    return ()


def fluents(expr: Expr, kind: FluentKind) -> tuple[int, ...]:
    """Sorted indices of the fluents of ``kind`` that ``expr`` mentions."""
    found: set[int] = set()
    stack = [expr]
    while stack:
        node = stack.pop()
        if isinstance(node, Fluent):
            if node.kind == kind:
                found.add(node.index)
        else:
            stack.extend(children(node))
    return tuple(sorted(found))


def is_random(expr: Expr) -> bool:
    """True if ``expr`` contains a Bernoulli, KronDelta or Discrete node."""
    if isinstance(expr, (Bernoulli, KronDelta, Discrete)):
        return True
    if isinstance(expr, Apply):
        return any(is_random(a) for a in expr.args)
    if isinstance(expr, IfThenElse):
        return is_random(expr.cond) or is_random(expr.then) or is_random(expr.other)
    return False


# ------------------------------------------------------------------------------------------- evaluation
Env = Callable[[Fluent], np.ndarray]


def evaluate(expr: Expr, env: Env) -> np.ndarray:
    """Value of a deterministic expression; ``env(fluent)`` gives an array of 0/1 values, and all those arrays
    broadcast together. Booleans count 0/1 in arithmetic; numbers are true when non-zero."""
    if isinstance(expr, Const):
        return np.asarray(expr.value)
    if isinstance(expr, EnumConst):
        return np.asarray(expr.index)
    if isinstance(expr, Fluent):
        return env(expr)
    if isinstance(expr, IfThenElse):
        return np.where(_as_bool(evaluate(expr.cond, env)), evaluate(expr.then, env), evaluate(expr.other, env))
    if isinstance(expr, (Bernoulli, KronDelta, Discrete)):
        raise RandomNestingError("a random draw (Bernoulli/KronDelta/Discrete) nested inside an expression")
    values = [evaluate(a, env) for a in expr.args]
    op = expr.op
    if op == "and":
        return functools.reduce(np.logical_and, [_as_bool(v) for v in values])
    if op == "or":
        return functools.reduce(np.logical_or, [_as_bool(v) for v in values])
    if op == "not":
        return np.logical_not(_as_bool(values[0]))
    if op == "<=>":
        return np.equal(_as_bool(values[0]), _as_bool(values[1]))
    nums = [_as_float(v) for v in values]
    if op == "+":
        return functools.reduce(np.add, nums)
    if op == "*":
        return functools.reduce(np.multiply, nums)
    if op == "neg":
        return -nums[0]
    if op == "/":
        with np.errstate(divide="ignore", invalid="ignore"):
            return nums[0] / nums[1]
    if op == "min":
        return functools.reduce(np.minimum, nums)
    if op == "max":
        return functools.reduce(np.maximum, nums)
    if op in FUNCTIONS:
        with np.errstate(all="ignore"):
            return FUNCTIONS[op][1](*nums)
    return _RELATIONAL[op](nums[0], nums[1])


def probability_true(expr: Expr, env: Env) -> np.ndarray:
    """P(next value = true) of a CPF expression: Bernoulli(p) gives p, KronDelta(b) and a plain deterministic
    expression give 1.0 where b holds, a condition over draws its ``condition_probability``; if-then-else selects
    per assignment. Raises ``RandomNestingError`` for a random draw elsewhere (inside arithmetic or a comparison)."""
    if isinstance(expr, Bernoulli):
        return _as_float(evaluate(expr.prob, env))
    if isinstance(expr, KronDelta):
        return _as_bool(evaluate(expr.value, env)).astype(np.float64)
    if isinstance(expr, IfThenElse):
        if is_random(expr.cond):
            p = condition_probability(expr.cond, env)
            return p * probability_true(expr.then, env) + (1.0 - p) * probability_true(expr.other, env)
        return np.where(_as_bool(evaluate(expr.cond, env)), probability_true(expr.then, env),
                        probability_true(expr.other, env))
    return condition_probability(expr, env)


def is_random_condition(expr: Expr) -> bool:
    """Whether ``expr`` is a condition ``condition_probability`` takes: ``and`` / ``or`` / ``not`` over deterministic
    parts and Bernoulli / KronDelta draws of deterministic arguments (or one such draw)."""
    if isinstance(expr, Bernoulli):
        return not is_random(expr.prob)
    if isinstance(expr, KronDelta):
        return not is_random(expr.value)
    if isinstance(expr, Apply) and expr.op in ("and", "or", "not"):
        return all(is_random_condition(a) for a in expr.args)
    return not is_random(expr)


def condition_probability(expr: Expr, env: Env) -> np.ndarray:
    """P(``expr`` is true) for a condition of ``is_random_condition``: every draw in it is its own, so the draws are
    independent (``and``: the product of its parts' probabilities, ``or``: one minus the product of their
    complements, ``not``: the complement); a deterministic part is 0 or 1."""
    if isinstance(expr, Bernoulli):
        return _as_float(evaluate(expr.prob, env))
    if isinstance(expr, KronDelta):
        return _as_bool(evaluate(expr.value, env)).astype(np.float64)
    if isinstance(expr, Apply) and expr.op in ("and", "or", "not") and is_random(expr):
        parts = [condition_probability(a, env) for a in expr.args]
        if expr.op == "not":
            return 1.0 - parts[0]
        if expr.op == "and":
            return functools.reduce(np.multiply, parts)
        return 1.0 - functools.reduce(np.multiply, [1.0 - q for q in parts])
    return _as_bool(evaluate(expr, env)).astype(np.float64)


def distribution(expr: Expr, env: Env, k: int) -> np.ndarray:
    """The probabilities of the ``k`` values of an enum-valued CPF expression, on a new last axis of length ``k``:
    ``Discrete`` gives its listed probabilities, ``KronDelta(v)`` and a deterministic expression one-hot rows at the
    value index, if-then-else selects per assignment (or mixes, under a ``Bernoulli`` condition)."""
    if isinstance(expr, Discrete):
        probs = [_as_float(evaluate(p, env)) for p in expr.probs]
        return np.stack(np.broadcast_arrays(*probs), axis=-1)
    if isinstance(expr, IfThenElse):
        then, other = distribution(expr.then, env, k), distribution(expr.other, env, k)
        if is_random(expr.cond):
            p = condition_probability(expr.cond, env)[..., None]
            return p * then + (1.0 - p) * other
        return np.where(_as_bool(evaluate(expr.cond, env))[..., None], then, other)
    value = evaluate(expr.value if isinstance(expr, KronDelta) else expr, env)
    index = np.asarray(value).astype(np.int64)
    return (index[..., None] == np.arange(k)).astype(np.float64)


def _as_bool(value: np.ndarray) -> np.ndarray:
    value = np.asarray(value)
    return value if value.dtype == bool else value != 0


def _as_float(value: np.ndarray) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


# -------------------------------------------------------------------------------------------------- text
_INFIX = {"and": " ^ ", "or": " | ", "+": " + ", "*": " * ", "/": " / ", "<=>": " <=> ",
          **{op: f" {op} " for op in _RELATIONAL}}


def to_text(expr: Expr, state_names: Mapping[int, str] | tuple[str, ...],
            action_names: Mapping[int, str] | tuple[str, ...]) -> str:
    """RDDL-like text of a ground expression, with fluents named (``running(c1) ^ ~reboot(c1)``)."""

    def show(node: Expr) -> str:
        if isinstance(node, Const):
            v = node.value
            return ("true" if v else "false") if isinstance(v, bool) else repr(float(v))
        if isinstance(node, EnumConst):
            return node.name
        if isinstance(node, Discrete):
            return f"Discrete({node.type}, {', '.join(show(p) for p in node.probs)})"
        if isinstance(node, Fluent):
            return (state_names if node.kind == "state" else action_names)[node.index]
        if isinstance(node, IfThenElse):
            return f"if ({show(node.cond)}) then {show(node.then)} else {show(node.other)}"
        if isinstance(node, Bernoulli):
            return f"Bernoulli({show(node.prob)})"
        if isinstance(node, KronDelta):
            return f"KronDelta({show(node.value)})"
        if node.op == "not":
            return f"~{show(node.args[0])}"
        if node.op == "neg":
            return f"-{show(node.args[0])}"
        if node.op in ("min", "max") or node.op in FUNCTIONS:
            return f"{node.op}[{', '.join(show(a) for a in node.args)}]"
        return "(" + _INFIX[node.op].join(show(a) for a in node.args) + ")"

    return show(expr)
