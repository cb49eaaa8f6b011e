"""Factored expectations for the exact solver: ``E[V(s') | s, u]`` for every state s and transition signature u,
by contracting the value tensor with one next-state block at a time (variable elimination), never a dense
``S x S`` transition matrix.

Given ``(s, a)`` the next-state blocks are independent (``planner.agents.exact_space``), so
``P(s' | s, a) = prod_b P_b(s'_b | s, a)`` and ``P_b`` reads only the blocks that hold the parents of b's members:
a ``BlockFactor`` is that table, ``(|parent block|...) + (|b|, n_classes)``. Flat actions that no transition can tell
apart share one *signature*; a factor's classes are the signatures its members can tell apart.

The contraction keeps one tensor whose axes are next-state blocks not yet summed out, current-state blocks that
some summed factor read, and one action axis (the signatures the summed factors tell apart: a common refinement,
so an action-independent factor is paid once, not once per signature). Summing out next block b multiplies in b's
factor and sums over b's values: ``T'(rest', C u pa(b), a) = sum_v T(rest', v, C, a) F_b(pa(b), v, a)``. The order
minimizes the summed size of the intermediate tensors (``plan``, exact for up to ``_DP_BLOCKS`` blocks). Signatures
are split into groups whose largest intermediate stays below ``max_entries`` (memory), each contracted on its own.

Measured on sysadmin_inst_mdp__4 (2^20 states, 21 signatures, 20 blocks; shared 2-core machine): one backup of every
state takes 14 s CPU, the 40-step backward induction 10 minutes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.agents.base import AgentError
from planner.agents.exact_space import StateSpace
from planner.mdp import FactoredMDP, MDPError

# Entries (float64) of the largest intermediate tensor of one contraction: 2^26 entries = 512 MiB (a step holds up
# to four such buffers).
MAX_ENTRIES = 2**26
_LEAK_TOL = 1e-9
# Exact elimination orders (dynamic programming over the 2^m sets of blocks, with a (2^m, signatures) hash table)
# up to this many blocks; greedy beyond.
_DP_BLOCKS = 20


@dataclass(frozen=True)
class BlockFactor:
    """``P_b(v | parent blocks, class)``: ``table`` (|parent block| for each of ``parents``) + (|b|, n_classes);
    ``classes`` (U,) the class of every transition signature."""

    block: int
    parents: tuple[int, ...]
    table: np.ndarray
    classes: np.ndarray

    def at(self, values: tuple[int, ...]) -> BlockFactor:
        """The factor with its parent blocks fixed to ``values`` (one value index per block of the space)."""
        return BlockFactor(self.block, (), self.table[tuple(values[c] for c in self.parents)], self.classes)


def _broadcast_index(space: StateSpace, parents: tuple[int, ...], variables: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Index arrays that read a table over ``variables`` on the joint values of the blocks ``parents``: each
    broadcasts along its block's axis (len(parents) axes)."""
    index = []
    for p in variables:
        shape = [1] * len(parents)
        shape[parents.index(int(space.block_of[p]))] = -1
        index.append(space.variable_values(p).reshape(shape))
    return tuple(index)


def _parent_blocks(space: StateSpace, variables: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(sorted({int(space.block_of[p]) for p in variables}))


def block_factors(mdp: FactoredMDP, space: StateSpace, representative: np.ndarray) -> tuple[BlockFactor, ...]:
    """One factor per block of ``space``; ``representative`` (U,) a flat action of each transition signature.

    A block whose members read intermediates gets a factor over every block of the current state, its classes the
    signatures themselves. Raises ``AgentError`` when the dynamics put probability outside the values a block allows
    (an invariant that the dynamics do not preserve) or an intermediate is stochastic."""
    factors = []
    extended = _extended_states(mdp, space, representative) if mdp.intermediates else None
    for b, block in enumerate(space.blocks):
        if extended is not None and any(p >= mdp.n_states for i in block.members for p in mdp.transitions[i].parents):
            factors.append(_whole_state_factor(mdp, space, b, representative, extended))
            continue
        member_classes = np.stack([mdp.transitions[i].action_class[representative] for i in block.members], axis=1)
        _, first, classes = np.unique(member_classes, axis=0, return_index=True, return_inverse=True)
        classes = classes.reshape(-1)
        parents = _parent_blocks(space, tuple(p for i in block.members for p in mdp.transitions[i].parents))
        table = np.ones(tuple(space.shape[c] for c in parents) + (block.size, len(first)))
        for j, i in enumerate(block.members):
            tr = mdp.transitions[i]
            rows = tr.table[_broadcast_index(space, parents, tr.parents)] if tr.parents else \
                tr.table.reshape((1,) * len(parents) + tr.table.shape)        # (pa..., K_i, card_i)
            rows = rows[..., member_classes[first, j], :][..., block.values[:, j]]   # (pa..., K_b, |b|)
            table *= np.swapaxes(rows, -1, -2)
        leak = float(np.abs(1.0 - table.sum(axis=-2)).max(initial=0.0))
        if leak > _LEAK_TOL:
            raise AgentError(f"exact: the dynamics of {mdp.name} put probability {leak:.3g} outside the states "
                             f"allowed by its invariants")
        table.setflags(write=False)
        factors.append(BlockFactor(b, parents, table, classes))
    return tuple(factors)


def _extended_states(mdp: FactoredMDP, space: StateSpace, actions: np.ndarray) -> np.ndarray:
    """Every state of ``space`` extended by its intermediates under each of ``actions`` (U,): (U, S, n + m)."""
    states = space.states
    try:
        flat = mdp.extend_states(np.tile(states, (len(actions), 1)), np.repeat(actions, states.shape[0]))
    except MDPError as exc:
        raise AgentError(f"exact: {exc}; only deterministic intermediates are supported") from None
    return flat.reshape(len(actions), states.shape[0], -1)


def _whole_state_factor(mdp: FactoredMDP, space: StateSpace, b: int, representative: np.ndarray,
                        extended: np.ndarray) -> BlockFactor:
    """The factor of block ``b`` over every current block, one class per signature, from the ``extended`` states
    (U, S, n + m) of ``_extended_states``."""
    block, n_sig = space.blocks[b], len(representative)
    table = np.ones(space.shape + (block.size, n_sig))
    for j, i in enumerate(block.members):
        tr = mdp.transitions[i]
        rows = tr.table[tuple(extended[:, :, p] for p in tr.parents) + (tr.action_class[representative][:, None],)]
        rows = rows[..., block.values[:, j]]                                    # (U, S, |b|)
        table *= np.transpose(rows, (1, 2, 0)).reshape(table.shape)
    leak = float(np.abs(1.0 - table.sum(axis=-2)).max(initial=0.0))
    if leak > _LEAK_TOL:
        raise AgentError(f"exact: the dynamics of {mdp.name} put probability {leak:.3g} outside the states "
                         f"allowed by its invariants")
    table.setflags(write=False)
    return BlockFactor(b, tuple(range(len(space.shape))), table, np.arange(n_sig))


def reward_table(mdp: FactoredMDP, space: StateSpace) -> np.ndarray:
    """R(s, a) for every flat action and state: (N_a, S)."""
    m = len(space.shape)
    total = np.zeros((mdp.n_actions,) + space.shape)
    n = mdp.n_states
    if any(p >= n for term in mdp.rewards for p in term.parents):
        extended = _extended_states(mdp, space, np.arange(mdp.n_actions))               # (N_a, S, n + m)
        for term in mdp.rewards:
            values = term.table[tuple(extended[:, :, p] for p in term.parents) + (term.action_class[:, None],)]
            total += np.broadcast_to(values, extended.shape[:2]).reshape(total.shape)
        return total.reshape(mdp.n_actions, -1)
    for term in mdp.rewards:
        parents = _parent_blocks(space, term.parents)
        table = term.table[_broadcast_index(space, parents, term.parents)] if term.parents else \
            term.table.reshape((1,) * len(parents) + term.table.shape)          # (pa..., K)
        per_action = np.moveaxis(table[..., term.action_class], -1, 0)           # (N_a, pa...)
        shape = [mdp.n_actions] + [space.shape[c] if c in parents else 1 for c in range(m)]
        total += per_action.reshape(shape)
    return total.reshape(mdp.n_actions, -1)


@dataclass(frozen=True)
class Plan:
    """An elimination order for a group of signatures and what each step needs, computed once.

    ``order`` (m,) blocks; ``entries``: the largest result tensor on the way (float64 entries, action axis
    included); per step, ``old_of``/``own_of`` (K,): for each class of the step's result its class in the tensor
    before the step and in the summed factor, and ``keys`` the layout order of the labels (``_layout_keys``);
    ``classes`` (G,): the final class of each signature of the group."""

    order: tuple[int, ...]
    entries: int
    old_of: tuple[np.ndarray, ...]
    own_of: tuple[np.ndarray, ...]
    keys: tuple[dict[int, tuple[int, int]], ...]
    classes: np.ndarray


def _refine(current: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Common refinement of two class maps over the same signatures: (new class (G,), its class in ``current``,
    its class in ``other``)."""
    width = int(other.max(initial=0)) + 1
    pairs, new = np.unique(current * width + other, return_inverse=True)
    return new.reshape(-1), pairs // width, pairs % width


def _class_counts(classes: np.ndarray) -> np.ndarray:
    """For every subset E of blocks (bit mask, 2^m), the number of distinct rows of ``classes[:, E]``: ``classes``
    (G, m) the block classes of each signature. Rows are compared by a 64-bit hash built one block at a time."""
    n_sig, m = classes.shape
    hashes = np.zeros((1, n_sig), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for j in range(m):
            mixed = hashes * np.uint64(0x9E3779B97F4A7C15) + (classes[:, j].astype(np.uint64) + np.uint64(1))
            hashes = np.concatenate([hashes, mixed])
    ordered = np.sort(hashes, axis=1)
    return 1 + np.count_nonzero(ordered[:, 1:] != ordered[:, :-1], axis=1)


def plan(factors: tuple[BlockFactor, ...], shape: tuple[int, ...], group: np.ndarray) -> Plan:
    """The elimination order for the signatures ``group`` that minimizes the summed size of the intermediate
    tensors: dynamic programming over the sets of summed-out blocks, since the tensor after summing out a set E
    has the axes (next blocks not in E) + (current blocks read by E) + (the signature classes E tells apart),
    whatever the order within E. Up to ``_DP_BLOCKS`` blocks; beyond, greedy (smallest next tensor first)."""
    m = len(shape)
    classes = np.stack([f.classes[group] for f in factors], axis=1) if m else np.zeros((len(group), 0), np.int64)
    log_card = np.log2(np.asarray(shape, dtype=np.float64))
    parents = [sum(1 << c for c in f.parents) for f in factors]
    order, entries = _greedy_order(classes, log_card, parents) if m > _DP_BLOCKS else \
        _optimal_order(classes, log_card, parents)
    return _schedule(factors, group, order, entries)


def _schedule(factors: tuple[BlockFactor, ...], group: np.ndarray, order: tuple[int, ...], entries: int) -> Plan:
    """The per-step class maps and layout keys of ``order``."""
    classes = np.zeros(len(group), dtype=np.int64)
    old_of, own_of = [], []
    for b in order:
        classes, old, own = _refine(classes, factors[b].classes[group])
        old_of.append(old)
        own_of.append(own)
    return Plan(order, entries, tuple(old_of), tuple(own_of), _layout_keys(factors, order, len(factors)), classes)


def _optimal_order(classes: np.ndarray, log_card: np.ndarray, parents: list[int]) -> tuple[tuple[int, ...], int]:
    """The order and peak entries of the dynamic program over sets of summed-out blocks (see ``plan``)."""
    m = len(parents)
    n_sets = 1 << m
    read = np.zeros(n_sets, dtype=np.int64)
    for j in range(m):
        read[1 << j: 1 << (j + 1)] = read[: 1 << j] | parents[j]
    sets = np.arange(n_sets, dtype=np.int64)
    log_size = np.zeros(n_sets)
    for j in range(m):
        log_size += (((sets >> j) & 1) == 0) * log_card[j] + ((read >> j) & 1) * log_card[j]
    size = np.exp2(log_size) * _class_counts(classes)
    popcount = np.zeros(n_sets, dtype=np.int64)
    for j in range(m):
        popcount += (sets >> j) & 1
    best = np.full(n_sets, np.inf)
    best[0] = 0.0
    last = np.zeros(n_sets, dtype=np.int64)
    for k in range(1, m + 1):
        layer = sets[popcount == k]
        cost = np.full(len(layer), np.inf)
        for j in range(m):
            has = ((layer >> j) & 1) == 1
            before = best[layer[has] ^ (1 << j)]
            better = before < cost[has]
            idx = np.flatnonzero(has)[better]
            cost[idx], last[layer[idx]] = before[better], j
        best[layer] = cost + size[layer]
    order, mask = [], n_sets - 1
    while mask:
        order.append(int(last[mask]))
        mask ^= 1 << order[-1]
    order.reverse()
    masks = np.cumsum([1 << b for b in order], dtype=np.int64)
    return tuple(order), int(max(size[masks], default=1))


def _greedy_order(classes: np.ndarray, log_card: np.ndarray, parents: list[int]) -> tuple[tuple[int, ...], int]:
    """Sum out, at each step, the block whose result tensor is smallest (ties: the lowest block)."""
    m = len(parents)
    summed, read, order, peak = 0, 0, [], 0.0
    for _ in range(m):
        best: tuple[float, int] | None = None
        for j in (j for j in range(m) if not (summed >> j) & 1):
            s, r = summed | (1 << j), read | parents[j]
            cols = [b for b in range(m) if (s >> b) & 1]
            log_size = sum(log_card[b] for b in range(m) if not (s >> b) & 1) + \
                sum(log_card[b] for b in range(m) if (r >> b) & 1)
            size = 2.0 ** log_size * len(np.unique(classes[:, cols], axis=0))
            if best is None or size < best[0]:
                best = (size, j)
        assert best is not None  # the loop runs m times and one block is left to sum each time
        size, j = best
        summed, read, peak = summed | (1 << j), read | parents[j], max(peak, size)
        order.append(j)
    return tuple(order), int(peak)


def signature_groups(factors: tuple[BlockFactor, ...], shape: tuple[int, ...], n_signatures: int,
                     max_entries: int = MAX_ENTRIES) -> list[tuple[np.ndarray, Plan]]:
    """Split the signatures into consecutive groups whose largest intermediate stays within ``max_entries``, each
    with its plan."""
    pending, groups = [np.arange(n_signatures)], []
    while pending:
        group = pending.pop(0)
        group_plan = plan(factors, shape, group)
        if group_plan.entries <= max_entries or len(group) == 1:
            if group_plan.entries > max_entries:
                raise AgentError(f"exact: one transition signature needs {group_plan.entries} float64 entries at "
                                 f"once, above {max_entries}")
            groups.append((group, group_plan))
        else:
            half = len(group) // 2
            pending[:0] = [group[:half], group[half:]]
    return groups


class Workspace:
    """Reusable flat float64 buffers: fresh memory costs a page fault per page on first touch (measured: as much as
    the arithmetic of a contraction step), reused memory does not."""

    SLOTS = 4

    def __init__(self) -> None:
        self._buffers: list[np.ndarray] = [np.empty(0) for _ in range(self.SLOTS)]

    def array(self, slot: int, shape: tuple[int, ...]) -> np.ndarray:
        """A C-contiguous (uninitialized) array of ``shape`` in buffer ``slot``."""
        size = math.prod(shape)
        if self._buffers[slot].size < size:
            self._buffers[slot] = np.empty(size)
        return self._buffers[slot][:size].reshape(shape)

    def free(self, *busy: int | None) -> int:
        """The first slot not in ``busy``."""
        return next(s for s in range(self.SLOTS) if s not in busy)


def _layout_keys(factors: tuple[BlockFactor, ...], order: tuple[int, ...],
                 m: int) -> tuple[dict[int, tuple[int, int]], ...]:
    """For every step i, a sort key per label for the axes after the step's own (its parents and summed block):
    labels used at a later step first, by that step; then labels never used again, the most recently retired
    first, so the retired ones form a trailing block that no later step moves (long contiguous runs for the
    copies that bring a step's axes to the front)."""
    uses: dict[int, list[int]] = {}
    for j, b in enumerate(order):
        for c in factors[b].parents:
            uses.setdefault(m + c, []).append(j)
        uses.setdefault(b, []).append(j)
    return tuple({label: next(((0, j) for j in steps if j >= i), (1, -steps[-1])) for label, steps in uses.items()}
                 for i in range(len(order)))


def expected_values(value: np.ndarray, factors: tuple[BlockFactor, ...], shape: tuple[int, ...],
                    group: np.ndarray, group_plan: Plan, work: Workspace, every_state: bool = True) -> np.ndarray:
    """``E[value(s') | s, u]`` for the signatures ``group`` (G,) along ``group_plan``: (S, G) over every current state
    (``every_state``; blocks no factor reads are broadcast), or (1, G) when the factors are fixed to one state
    (``BlockFactor.at``). ``value``: (prod(shape),) over next states.

    The tensor is (action class,) + one axis per label (next block b -> b, current block c -> m + c). A step lays it
    out (one copy, unless it already is) as (class, the parents it holds, b, the rest R flattened) and writes each
    result class as (parents..., R): ``sum_v source[old class, :, v] * table[own class, ..., v]``, broadcasts over the
    contiguous R; for a binary block ``source_1 + (source_0 - source_1) * table_0``, one product less."""
    m = len(shape)

    def card(label: int) -> int:
        return shape[label % m]

    tensor = value.reshape((1,) + shape)
    axes = list(range(m))
    slot: int | None = None                                   # the workspace slot holding ``tensor``
    for i, b in enumerate(group_plan.order):
        f = factors[b]
        old_of, own_of = group_plan.old_of[i], group_plan.own_of[i]
        parents = [m + c for c in f.parents]
        held = [a for a in parents if a in axes]
        rest = sorted((a for a in axes if a != b and a not in parents), key=group_plan.keys[i].__getitem__)
        layout = held + [b] + rest
        if layout != axes:
            slot = work.free(slot)
            moved = work.array(slot, tensor.shape[:1] + tuple(card(a) for a in layout))
            np.copyto(moved, tensor.transpose([0] + [1 + axes.index(a) for a in layout]))
            tensor = moved
        n_rest = math.prod(card(a) for a in rest)
        source = tensor.reshape(tensor.shape[0], math.prod(card(a) for a in held), card(b), n_rest)
        broadcast = tuple(card(a) if a in held else 1 for a in parents) + (n_rest,)
        out_slot = work.free(slot)
        result = work.array(out_slot, (len(old_of),) + tuple(card(a) for a in parents) + (n_rest,))
        spare = work.array(work.free(slot, out_slot), (tensor.shape[0],) + broadcast if card(b) == 2 else
                           result.shape[1:])
        differences: set[int] = set()
        for k, (old, own) in enumerate(zip(old_of.tolist(), own_of.tolist(), strict=True)):
            table = f.table[..., own]                                             # (pa..., |b|)
            if card(b) == 2:                       # spare[old] = source_0 - source_1, once per old class
                if old not in differences:
                    np.subtract(source[old, :, 0], source[old, :, 1], out=spare[old].reshape(source.shape[1], -1))
                    differences.add(old)
                np.multiply(spare[old], table[..., 0, None], out=result[k])
                result[k] += source[old, :, 1].reshape(broadcast)
                continue
            for v in range(card(b)):
                if v == 0:
                    np.multiply(source[old, :, v].reshape(broadcast), table[..., v, None], out=result[k])
                else:
                    np.multiply(source[old, :, v].reshape(broadcast), table[..., v, None], out=spare)
                    result[k] += spare
        axes, slot = parents + rest, out_slot
        tensor = result.reshape((len(old_of),) + tuple(card(a) for a in axes))
    read = sorted(a - m for a in axes)
    tensor = tensor.transpose([0] + [1 + axes.index(m + c) for c in read])
    if every_state and len(read) < m:
        full = [tensor.shape[0]] + [shape[c] if c in read else 1 for c in range(m)]
        tensor = np.broadcast_to(tensor.reshape(full), (tensor.shape[0],) + shape)
    return tensor.reshape(tensor.shape[0], -1).T[:, group_plan.classes]
