"""Exact finite-horizon backward induction over the flat state space, restricted to the states that respect the
MDP's invariants. The ground truth for tests and the ceiling of the leaderboard, for small instances only.

State set: the variables are split into *blocks*: every variable outside an invariant is a block of its own; the
members of an invariant (or of several overlapping invariants) form one block whose values are the assignments
allowed by those invariants (exactly-one: ``m`` one-hot rows, at-most-one: those plus all-false). The restricted states
are the Cartesian product of the blocks, numbered in C order (block 0 most significant), so a value table is a
dense tensor of shape ``(|block_0|, ..., |block_{m-1}|)``.

Dynamics: given ``(s, a)``, the next-state variables are independent, so ``P(s' | s, a) = prod_b P_b(s'_b | s, a)``
with ``P_b(v) = prod_{i in b} P(x'_i = v_i | s, a)``. The expected next value is a contraction of the value tensor
with one block distribution at a time (the first one a matrix product), chunked over (state, action) pairs to bound
memory. Flat actions that no transition can tell apart share one "transition signature", so the contraction is paid
per signature, not per flat action. Probability mass that the dynamics put outside the restricted set (an invariant
the dynamics do not preserve) is an error.

Value tables ``V_k`` (k = steps left) are computed once per MDP, extended on demand, and shared by every agent and by
``optimal_value`` for the same MDP object.
"""

from __future__ import annotations

import itertools
import math
import weakref
from dataclasses import dataclass

import numpy as np

from planner.agents.base import SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.mdp import FactoredMDP

DEFAULT_MAX_STATES = 2**16
_MERGED_BLOCK_LIMIT = 20
_LEAK_TOL = 1e-9
_CHUNK_ENTRIES = 2**22
_MERGED_SIZE = 64


@dataclass(frozen=True)
class Block:
    """One group of variables: ``members`` (m,) and the allowed joint ``values`` (V, m)."""

    members: tuple[int, ...]
    values: np.ndarray

    @property
    def size(self) -> int:
        return int(self.values.shape[0])


def _invariant_blocks(mdp: FactoredMDP) -> list[tuple[int, ...]]:
    """Connected components of the invariants' member sets (overlapping invariants are merged)."""
    comps: list[set[int]] = []
    for inv in mdp.invariants:
        members = set(inv.members)
        touching = [c for c in comps if c & members]
        for c in touching:
            members |= c
            comps.remove(c)
        comps.append(members)
    return sorted(tuple(sorted(c)) for c in comps)


def _block_values(mdp: FactoredMDP, members: tuple[int, ...]) -> np.ndarray:
    """The assignments (V, m) of ``members`` allowed by every invariant inside them."""
    invs = [inv for inv in mdp.invariants if set(inv.members) <= set(members)]
    m = len(members)
    if len(invs) == 1 and len(invs[0].members) == m:
        eye = np.eye(m, dtype=np.int64)
        return eye if invs[0].kind == "exactly_one" else np.vstack([np.zeros((1, m), dtype=np.int64), eye])
    if m > _MERGED_BLOCK_LIMIT:
        raise AgentError(f"exact: {mdp.name} has {m} variables in overlapping invariants; at most "
                         f"{_MERGED_BLOCK_LIMIT} can be enumerated")
    grid = np.array(list(itertools.product((0, 1), repeat=m)), dtype=np.int64)
    keep = np.ones(len(grid), dtype=bool)
    for inv in invs:
        count = grid[:, [members.index(x) for x in inv.members]].sum(axis=1)
        keep &= (count == 1) if inv.kind == "exactly_one" else (count <= 1)
    return grid[keep]


class StateSpace:
    """The invariant-respecting states of an MDP as a product of blocks; ``states`` (S, n) in C order."""

    def __init__(self, mdp: FactoredMDP, max_states: int) -> None:
        self.name, self.state_names = mdp.name, mdp.state_names
        in_invariant = {m for inv in mdp.invariants for m in inv.members}
        groups = [(i,) for i in range(mdp.n_states) if i not in in_invariant] + _invariant_blocks(mdp)
        groups.sort(key=lambda members: members[0])
        full = math.prod(int(c) for c in mdp.cardinality)
        blocks = []
        for members in groups:
            free = len(members) == 1 and members[0] not in in_invariant
            values = np.arange(int(mdp.cardinality[members[0]]), dtype=np.int64)[:, None] if free else \
                _block_values(mdp, members)
            blocks.append(Block(members, values))
        self.blocks = tuple(blocks)
        self.shape = tuple(b.size for b in self.blocks)
        self.size = math.prod(self.shape)
        if self.size > max_states:
            restricted = f" ({full} without the invariants)" if full != self.size else ""
            raise AgentError(f"exact: {mdp.name} has {self.size} states{restricted}, above max_states={max_states}")
        self.states = np.zeros((self.size, mdp.n_states), dtype=np.int64)
        grids = np.indices(self.shape).reshape(len(self.shape), -1) if self.shape else np.zeros((0, 1), np.int64)
        for b, block in enumerate(self.blocks):
            self.states[:, list(block.members)] = block.values[grids[b]]
        self._lookup = [{tuple(row): v for v, row in enumerate(block.values.tolist())} for block in self.blocks]

    def index(self, state: np.ndarray) -> int:
        """The flat index of ``state`` (n,); ``AgentError`` if it violates an invariant."""
        flat = 0
        for block, lookup, size in zip(self.blocks, self._lookup, self.shape, strict=True):
            value = lookup.get(tuple(int(state[m]) for m in block.members))
            if value is None:
                names = ", ".join(self.state_names[m] for m in block.members)
                raise AgentError(f"exact: the state violates the invariants of {self.name} on {names}")
            flat = flat * size + value
        return flat


def _gather(table: np.ndarray, parents: tuple[int, ...], states: np.ndarray) -> np.ndarray:
    """``table`` read at every state's parent values: (S,) + the table's non-parent axes."""
    picked = table[tuple(states[:, p] for p in parents)]
    return np.broadcast_to(picked, (len(states),) + table.shape[len(parents):])


class ExactSolver:
    """Backward induction tables for one MDP: ``rewards`` (S, N_a), block distributions, ``V_k`` (S,) per k.

    The solver keeps no reference to the MDP, so the per-MDP cache below can drop it when the MDP is freed.
    """

    def __init__(self, mdp: FactoredMDP, max_states: int = DEFAULT_MAX_STATES) -> None:
        self.space = StateSpace(mdp, max_states)
        states = self.space.states
        self.rewards = np.zeros((self.space.size, mdp.n_actions))
        for term in mdp.rewards:
            table = _gather(term.table, term.parents, states)                         # (S, K)
            self.rewards += table[:, term.action_class]
        signatures = np.stack([tr.action_class for tr in mdp.transitions], axis=1) if mdp.transitions else \
            np.zeros((mdp.n_actions, 0), dtype=np.int32)
        uniq, self.signature = np.unique(signatures, axis=0, return_inverse=True)
        self.signature = self.signature.reshape(-1)
        self.representative = np.array([int(np.flatnonzero(self.signature == u)[0]) for u in range(len(uniq))])
        self.block_dists = self._merge(self._block_distributions(mdp))
        self.shape = tuple(d.shape[2] for d in self.block_dists)
        self.values: list[np.ndarray] = [np.zeros(self.space.size)]

    def _block_distributions(self, mdp: FactoredMDP) -> list[np.ndarray]:
        """For every block, P_b(v | s, u) of shape (S, U, V_b), U = number of transition signatures."""
        states = self.space.states
        next_dists = []
        for tr in mdp.transitions:
            table = _gather(tr.table, tr.parents, states)                              # (S, K, card)
            next_dists.append(table[:, tr.action_class[self.representative], :])      # (S, U, card)
        dists, mass = [], np.ones((self.space.size, len(self.representative)))
        for block in self.space.blocks:
            prob = np.ones((self.space.size, len(self.representative), block.size))
            for j, member in enumerate(block.members):
                prob *= next_dists[member][:, :, block.values[:, j]]
            mass *= prob.sum(axis=2)
            dists.append(prob)
        leak = float(np.abs(1.0 - mass).max(initial=0.0))
        if leak > _LEAK_TOL:
            raise AgentError(f"exact: the dynamics of {mdp.name} put probability {leak:.3g} outside the states "
                             f"allowed by its invariants")
        return dists

    def _merge(self, dists: list[np.ndarray]) -> list[np.ndarray]:
        """Merge consecutive blocks (C order is kept) into blocks of up to ``_MERGED_SIZE`` joint values (16 for the
        largest state sets, to bound memory), so that the first contraction is a real matrix product."""
        pairs = self.space.size * len(self.representative)
        target = _MERGED_SIZE if pairs <= 2**18 else _MERGED_SIZE // 4
        merged: list[np.ndarray] = []
        for dist in dists:
            if merged and merged[-1].shape[2] * dist.shape[2] <= target:
                last = merged.pop()
                dist = (last[:, :, :, None] * dist[:, :, None, :]).reshape(last.shape[0], last.shape[1], -1)
            merged.append(dist)
        return merged

    def expected_next(self, value: np.ndarray, states: np.ndarray) -> np.ndarray:
        """E[value(s') | s, u] (len(states), U) for the state indices ``states`` and every transition signature."""
        n_sig = len(self.representative)
        pairs_s = np.repeat(states, n_sig)
        pairs_u = np.tile(np.arange(n_sig), len(states))
        out = np.empty(len(pairs_s))
        if not self.space.blocks:
            return np.full((len(states), n_sig), float(value[0]))
        shape = self.shape
        rest = self.space.size // shape[-1]
        chunk = max(1, _CHUNK_ENTRIES // max(rest, 1))
        for start in range(0, len(pairs_s), chunk):
            s, u = pairs_s[start:start + chunk], pairs_u[start:start + chunk]
            x = value.reshape(rest, shape[-1]) @ self.block_dists[-1][s, u].T          # (rest, c)
            for b in range(len(shape) - 2, -1, -1):
                x = x.reshape(-1, shape[b], len(s))
                x = (x * self.block_dists[b][s, u].T[None]).sum(axis=1)
            out[start:start + chunk] = x.reshape(-1)
        return out.reshape(len(states), n_sig)

    def value_table(self, steps: int) -> np.ndarray:
        """V_steps (S,): the optimal expected sum of the next ``steps`` rewards (computed once, then cached)."""
        all_states = np.arange(self.space.size)
        while len(self.values) <= steps:
            q = self.rewards + self.expected_next(self.values[-1], all_states)[:, self.signature]
            table = q.max(axis=1)
            table.setflags(write=False)
            self.values.append(table)
        return self.values[steps]

    def q_values(self, state: np.ndarray, steps: int) -> np.ndarray:
        """Q_steps(state, a) (N_a,) for every flat action, ``steps >= 1``."""
        index = self.space.index(state)
        future = self.value_table(steps - 1)
        return self.rewards[index] + self.expected_next(future, np.array([index]))[0, self.signature]


_SOLVERS: dict[int, tuple[weakref.ref, int, ExactSolver]] = {}


def solver_for(mdp: FactoredMDP, max_states: int = DEFAULT_MAX_STATES) -> ExactSolver:
    """The cached solver of ``mdp`` (one per MDP object), built on first use."""
    key = id(mdp)
    cached = _SOLVERS.get(key)
    if cached is not None and cached[0]() is mdp:
        if cached[2].space.size > max_states:
            raise AgentError(f"exact: {mdp.name} has {cached[2].space.size} states, above max_states={max_states}")
        return cached[2]
    solver = ExactSolver(mdp, max_states)
    # mypy cannot infer a lambda with default arguments; they bind key and the dict's pop at definition time
    _SOLVERS[key] = (weakref.ref(mdp, lambda _ref, key=key, pop=_SOLVERS.pop: pop(key, None)),  # type: ignore[misc]
                     max_states, solver)
    return solver


def optimal_value(mdp: FactoredMDP, state: np.ndarray | list[int], steps: int,
                  max_states: int = DEFAULT_MAX_STATES) -> float:
    """The optimal expected sum of the next ``steps`` rewards from ``state`` (rddlsim semantics, no terminal value)."""
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    solver = solver_for(mdp, max_states)
    return float(solver.value_table(int(steps))[solver.space.index(mdp.check_state(state))])


class ExactAgent(Agent):
    """Plays argmax_a Q*_k(s, a) from the cached backward-induction tables (k = lookahead truncated to steps left)."""

    name = "exact"
    options = (
        SEED_OPTION,
        Option("lookahead", int, 0, "decisions to plan for, truncated to the steps left; 0 = the whole remaining "
               "horizon", minimum=0),
        Option("max_states", int, DEFAULT_MAX_STATES, "refuse instances with more invariant-respecting states",
               minimum=1),
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        if self.config["lookahead"] == 0:
            self.config["lookahead"] = mdp.horizon
        self.solver = solver_for(mdp, self.config["max_states"])

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        q = self.solver.q_values(state, steps)
        action = self.break_tie(q)
        return Diagnostics(action=action, value=float(q[action]), iterations=steps, converged=True,
                           extra={"lookahead": steps, "states": self.solver.space.size})
