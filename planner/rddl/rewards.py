"""Splitting the ground reward into additive terms over few fluents.

The reward is split at top-level sums (``+``, ``-`` and constant multiples of sums); terms that read the same
state fluents and the same action fluents are merged, and all constants become one parentless term. Sysadmin
gives one ``running(c)`` term and one ``-0.75 * reboot(c)`` action-cost term per computer.

A term too large to tabulate that is a chain ``if c_1 then v_1 else if c_2 then v_2 ... else 0`` is split further
(``exclusive_pieces``): into ``if (c_i ^ ~c_j ...) then v_i else 0``, one per branch, where ``c_j`` ranges over the
earlier conditions that no candidate action excludes. The action part of a condition (its conjuncts that read only
action fluents) is evaluated on the candidates: where no candidate satisfies the action parts of ``c_i`` and
``c_j`` together, ``c_j`` is false whenever ``c_i`` holds, so the pieces sum to the chain on every candidate
(chromatic_dice: ``if assign-to(@ones) then ... else if assign-to(@twos) ...`` under ``sum assign-to <= 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


def _action_part(cond: E.Expr, actions: np.ndarray) -> np.ndarray:
    """``(N_a,)``: where the conjuncts of ``cond`` that read only action fluents hold on the candidate ``actions``
    (N_a, n_af) (all true without such conjuncts)."""
    parts = cond.args if isinstance(cond, E.Apply) and cond.op == "and" else (cond,)
    mask = np.ones(actions.shape[0], dtype=bool)
    for part in parts:
        if not E.fluents(part, "state") and E.fluents(part, "action") and not E.is_random(part):
            value = E.evaluate(part, lambda f: actions[:, f.index].astype(np.int64))
            mask &= np.broadcast_to(np.asarray(value) != 0, mask.shape)
    return mask


def exclusive_pieces(expr: E.Expr, actions: np.ndarray) -> list[E.Expr] | None:
    """The additive pieces of the if-then-else chain ``expr`` whose last else is 0 (see the module docstring), equal
    to it on every candidate of ``actions`` (N_a, n_af); None if ``expr`` is no such chain of two branches or more."""
    chain: list[tuple[E.Expr, E.Expr]] = []
    node = expr
    while isinstance(node, E.IfThenElse):
        chain.append((node.cond, node.then))
        node = node.other
    if len(chain) < 2 or not (isinstance(node, E.Const) and float(node.value) == 0.0):
        return None
    guards = [_action_part(cond, actions) for cond, _ in chain]
    pieces = []
    for i, (cond, value) in enumerate(chain):
        earlier = [E.apply("not", (chain[j][0],)) for j in range(i) if (guards[i] & guards[j]).any()]
        pieces.append(E.if_then_else(E.apply("and", (cond, *earlier)), value, E.Const(0.0)))
    return pieces
