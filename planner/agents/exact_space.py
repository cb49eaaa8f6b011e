"""The invariant-respecting states of an MDP as a product of blocks, for the exact solver.

Every variable outside an invariant is a block of its own; the members of an invariant (or of several overlapping
invariants) form one block whose values are the assignments allowed by those invariants (exactly-one: ``m`` one-hot
rows, at-most-one: those plus all-false). The restricted states are the Cartesian product of the blocks, numbered in
C order (block 0 most significant), so a value table is a dense tensor of shape ``(|block_0|, ..., |block_{m-1}|)``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from planner.agents.base import AgentError
from planner.mdp import FactoredMDP

_MERGED_BLOCK_LIMIT = 20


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


def blocks_of(mdp: FactoredMDP) -> tuple[Block, ...]:
    """The blocks of ``mdp``, ordered by their first member."""
    in_invariant = {m for inv in mdp.invariants for m in inv.members}
    groups = [(i,) for i in range(mdp.n_states) if i not in in_invariant] + _invariant_blocks(mdp)
    groups.sort(key=lambda members: members[0])
    blocks = []
    for members in groups:
        free = len(members) == 1 and members[0] not in in_invariant
        values = np.arange(int(mdp.cardinality[members[0]]), dtype=np.int64)[:, None] if free else \
            _block_values(mdp, members)
        blocks.append(Block(members, values))
    return tuple(blocks)


class StateSpace:
    """The invariant-respecting states of an MDP as a product of blocks (C order, block 0 most significant).

    ``max_states`` bounds ``size``; ``block_of[i]`` and ``position[i]`` locate state variable i in its block.
    """

    def __init__(self, mdp: FactoredMDP, max_states: int) -> None:
        self.name, self.state_names = mdp.name, mdp.state_names
        self.blocks = blocks_of(mdp)
        self.shape = tuple(b.size for b in self.blocks)
        self.size = math.prod(self.shape)
        if self.size > max_states:
            full = math.prod(int(c) for c in mdp.cardinality)
            restricted = f" ({full} without the invariants)" if full != self.size else ""
            raise AgentError(f"exact: {mdp.name} has {self.size} states{restricted}, above max_states={max_states}")
        self.block_of = np.zeros(mdp.n_states, dtype=np.int64)
        self.position = np.zeros(mdp.n_states, dtype=np.int64)
        for b, block in enumerate(self.blocks):
            self.block_of[list(block.members)] = b
            self.position[list(block.members)] = np.arange(len(block.members))
        self._lookup = [{tuple(row): v for v, row in enumerate(block.values.tolist())} for block in self.blocks]

    @cached_property
    def states(self) -> np.ndarray:
        """Every state (S, n) in index order (built on first use: S x n integers)."""
        states = np.zeros((self.size, len(self.state_names)), dtype=np.int64)
        grids = np.indices(self.shape).reshape(len(self.shape), -1) if self.shape else np.zeros((0, 1), np.int64)
        for b, block in enumerate(self.blocks):
            states[:, list(block.members)] = block.values[grids[b]]
        return states

    def block_values(self, state: np.ndarray) -> tuple[int, ...]:
        """The value index of every block in ``state`` (n,); ``AgentError`` if it violates an invariant."""
        out = []
        for block, lookup in zip(self.blocks, self._lookup, strict=True):
            value = lookup.get(tuple(int(state[m]) for m in block.members))
            if value is None:
                names = ", ".join(self.state_names[m] for m in block.members)
                raise AgentError(f"exact: the state violates the invariants of {self.name} on {names}")
            out.append(value)
        return tuple(out)

    def index(self, state: np.ndarray) -> int:
        """The flat index of ``state`` (n,); ``AgentError`` if it violates an invariant."""
        flat = 0
        for value, size in zip(self.block_values(state), self.shape, strict=True):
            flat = flat * size + value
        return flat

    def variable_values(self, variable: int) -> np.ndarray:
        """The value of state variable ``variable`` in each value of its block: (|block|,)."""
        return self.blocks[self.block_of[variable]].values[:, self.position[variable]]
