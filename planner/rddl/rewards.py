"""Splitting the ground reward into additive terms over few fluents.

The reward is split at top-level sums (``+``, ``-`` and constant multiples of sums); terms that read the same
state fluents and the same action fluents are merged, and all constants become one parentless term. Sysadmin
gives one ``running(c)`` term and one ``-0.75 * reboot(c)`` action-cost term per computer.
"""

from __future__ import annotations

from dataclasses import dataclass

from planner.rddl import expr as E


@dataclass(frozen=True)
class RewardPiece:
    """One additive piece of the reward: ``expr`` reads the state fluents ``state`` and action fluents ``action``."""

    expr: E.Expr
    state: tuple[int, ...]
    action: tuple[int, ...]


def additive_parts(expr: E.Expr) -> list[E.Expr]:
    """The summands of ``expr``, distributing constant factors over sums: ``2*(a+b) - c`` -> ``[2*a, 2*b, -c]``."""
    if isinstance(expr, E.Apply) and expr.op == "+":
        return [part for arg in expr.args for part in additive_parts(arg)]
    if isinstance(expr, E.Apply) and expr.op == "neg":
        return [E.apply("neg", (part,)) for part in additive_parts(expr.args[0])]
    if isinstance(expr, E.Apply) and expr.op == "*":
        sums = [a for a in expr.args if isinstance(a, E.Apply) and a.op in ("+", "neg")]
        consts = [a for a in expr.args if isinstance(a, E.Const)]
        if len(sums) == 1 and len(sums) + len(consts) == len(expr.args):
            return [E.apply("*", [*consts, part]) for part in additive_parts(sums[0])]
    return [expr]


def split_reward(expr: E.Expr) -> list[RewardPiece]:
    """Additive pieces of the reward, merged by (state fluents, action fluents), in order of first appearance;
    the constant piece, if any, comes last."""
    groups: dict[tuple[tuple[int, ...], tuple[int, ...]], list[E.Expr]] = {}
    constant = 0.0
    for part in additive_parts(expr):
        if isinstance(part, E.Const):
            constant += float(part.value)
            continue
        groups.setdefault((E.fluents(part, "state"), E.fluents(part, "action")), []).append(part)
    pieces = [RewardPiece(E.apply("+", parts), state, action) for (state, action), parts in groups.items()]
    if constant != 0.0 or not pieces:
        pieces.append(RewardPiece(E.Const(constant), (), ()))
    return pieces
