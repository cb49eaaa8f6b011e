"""The factored MDP: the one data type every part of the project consumes.

Conventions (see the design guide):

* ``n`` state variables; variable ``i`` takes values ``0 .. cardinality[i]-1``. For a boolean RDDL fluent,
  0 is false and 1 is true. For an enum- or object-valued fluent, value ``v`` is the ``v``-th value of its type in
  declaration order, and ``value_names[i]`` names them as RDDL writes them (``("@low", "@high")``, ``("c1", "c2")``);
  ``value_names`` is ``()`` when no variable has named values, else one tuple per variable (``()`` for a boolean).
* ``N_a`` candidate flat joint actions, ``actions[k]`` is the boolean assignment of every action fluent; row 0 is noop
  whenever noop is a candidate (the state-independent constraints allow it), and no other row is.
* ``legality``: the state-dependent constraints, one ``Legality`` factor per constraint conjunct that reads the state:
  flat action ``k`` is legal in state ``s`` iff ``table[s[parents] + (action_class[k],)]`` holds for every factor, with
  ``table`` a bool array ``tuple(cardinality[p] for p in parents) + (n_classes,)``. Without factors every candidate
  is legal in every state. ``legal_mask`` evaluates them for one state or a batch; ``default_action`` is what plays
  "noop" where noop is illegal (the first legal row).
* A ``Transition`` for variable ``i`` holds ``P(x'_i = v | x_parents, action class)`` as an array of shape
  ``tuple(cardinality[p] for p in parents) + (n_classes, cardinality[i])``. ``action_class[k]`` maps flat action
  ``k`` to the class index of the table (flat actions that the table cannot tell apart share a class).
* A ``RewardTerm`` holds a table of shape ``tuple(cardinality[p] for p in parents) + (n_classes,)``, also indexed
  by ``action_class``. ``R(s, a) = sum of every term``; an action-independent term has one class.
* ``init_state``: integer array ``(n,)``.
* ``intermediates``: variables of the *same* time slice computed from (s_t, a_t) before s_{t+1} is sampled.
  Intermediate ``j`` is variable ``n + j`` (named ``intermediate_names[j]``); its ``Transition`` has the shape of a
  CPT (parents' cardinalities, action classes, its own cardinality ``table.shape[-1]``) and its parents are state
  variables (``< n``) and earlier intermediates (``n .. n + j - 1``), so index order is a topological order.
  Transitions and reward terms may name parents ``>= n`` (legality factors may not). ``intermediate_kinds[j]`` is
  ``"decomposition"`` (a piece of a CPF the compiler split; its rows are one-hot, checked by ``validate``) or
  ``"interm"`` (an RDDL interm-fluent; may be stochastic). ``extended_cardinality`` is ``(n + m,)``, and
  ``evaluate_intermediates`` computes the extended state ``(n + m,)`` of one (s, a). Without intermediates the MDP
  and its file are exactly those of earlier versions.
* ``Invariant``: a group of boolean variables of which exactly one (``kind == "exactly_one"``) or at most one
  (``kind == "at_most_one"``) is true in every reachable state.

Instances are frozen: every array is read-only. ``save()`` writes a byte-deterministic ``.npz`` file.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import IO, TYPE_CHECKING, ClassVar, Literal

import numpy as np

from planner.errors import IPPCError

if TYPE_CHECKING:
    from planner.dynamics import StackedTables

FORMAT_VERSION = 1
# A file whose variables have value names (enum-valued fluents) is version 2: older code refuses it by its version check
# instead of loading a state it would name as booleans. Files without value names stay version 1, byte for byte.
VALUE_NAMES_VERSION = 2
# A file with legality factors (state-dependent preconditions) is version 3, whatever its value names; files without
# them keep version 1 or 2 byte for byte.
LEGALITY_VERSION = 3
# A file with intermediate variables is version 4, whatever else it holds; files without them keep versions 1-3 byte for
# byte.
INTERMEDIATES_VERSION = 4
READABLE_VERSIONS = (FORMAT_VERSION, VALUE_NAMES_VERSION, LEGALITY_VERSION, INTERMEDIATES_VERSION)
INVARIANT_KINDS = ("exactly_one", "at_most_one")
INTERMEDIATE_KINDS = ("decomposition", "interm")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_PROB_TOL = 1e-9


class MDPError(IPPCError, ValueError):
    """A FactoredMDP is malformed (raised by ``validate``) or a file cannot be loaded."""


def action_label(action_fluents: tuple[str, ...], row: np.ndarray) -> str:
    """The true action fluents of one flat action ``row`` ``(n_action_fluents,)`` joined by '+', or 'noop'."""
    true = [f for f, on in zip(action_fluents, row, strict=True) if on]
    return "+".join(true) if true else "noop"


def _frozen(array: np.ndarray, dtype: type | np.dtype) -> np.ndarray:
    out = np.array(array, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Transition:
    """CPT of one next-state variable.

    ``table``: ``(card[p] for p in parents) + (n_classes, card_self)``; ``action_class``: ``(N_a,)`` int.
    """

    parents: tuple[int, ...]
    action_class: np.ndarray
    table: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        object.__setattr__(self, "action_class", _frozen(self.action_class, np.int32))
        object.__setattr__(self, "table", _frozen(self.table, np.float64))

    @property
    def n_classes(self) -> int:
        return int(self.table.shape[-2])


@dataclass(frozen=True)
class _ActionTable:
    """A table over (state parents, action class): ``(card[p] for p in parents) + (n_classes,)`` of ``TABLE_DTYPE``;
    ``action_class``: ``(N_a,)`` int, the class of each flat action; ``label``: where it comes from."""

    TABLE_DTYPE: ClassVar[type] = np.float64

    parents: tuple[int, ...]
    action_class: np.ndarray
    table: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        object.__setattr__(self, "action_class", _frozen(self.action_class, np.int32))
        object.__setattr__(self, "table", _frozen(self.table, self.TABLE_DTYPE))

    @property
    def n_classes(self) -> int:
        return int(self.table.shape[-1])


@dataclass(frozen=True)
class RewardTerm(_ActionTable):
    """One additive reward term. ``table``: ``(card[p] for p in parents) + (n_classes,)`` float."""

    @property
    def action_dependent(self) -> bool:
        return self.n_classes > 1


@dataclass(frozen=True)
class Legality(_ActionTable):
    """One state-dependent legality factor: flat action ``k`` may be played in state ``s`` only if
    ``table[s[parents] + (action_class[k],)]``. ``table``: ``(card[p] for p in parents) + (n_classes,)`` bool;
    ``action_class``: ``(N_a,)`` int; ``label``: the constraint it comes from (``file:line: text``)."""

    TABLE_DTYPE: ClassVar[type] = bool

    def allows(self, states: np.ndarray) -> np.ndarray:
        """Which flat actions this factor allows in ``states`` (B, n) int: (B, N_a) bool."""
        rows = self.table[tuple(states[:, p] for p in self.parents)] if self.parents else self.table[None]
        return rows[:, self.action_class]


def legal_mask_of(legality: tuple[Legality, ...], n_actions: int, states: np.ndarray) -> np.ndarray:
    """Which of ``n_actions`` flat actions every factor of ``legality`` allows in ``states`` (B, n) int: (B, N_a)."""
    mask = np.ones((states.shape[0], n_actions), dtype=bool)
    for factor in legality:
        mask &= factor.allows(states)
    return mask


def default_action_of(legality: tuple[Legality, ...], n_actions: int, state: np.ndarray) -> int:
    """What plays noop in ``state`` (n,): row 0 when it is legal there, else the first legal row; ``MDPError`` when
    no action is legal (the domain has a dead end)."""
    if not legality:
        return 0
    legal = np.flatnonzero(legal_mask_of(legality, n_actions, np.asarray(state, dtype=np.int64)[None])[0])
    if not legal.size:
        raise MDPError("no action is legal in this state")
    return int(legal[0])


@dataclass(frozen=True)
class Invariant:
    """Exactly-one or at-most-one of the boolean variables ``members`` is true in every reachable state."""

    kind: Literal["exactly_one", "at_most_one"]
    members: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "members", tuple(int(m) for m in self.members))


@dataclass(frozen=True)
class FactoredMDP:
    """A finite-horizon factored MDP (see the module docstring for the array conventions)."""

    name: str
    domain: str
    state_names: tuple[str, ...]
    cardinality: np.ndarray
    action_fluents: tuple[str, ...]
    actions: np.ndarray
    transitions: tuple[Transition, ...]
    rewards: tuple[RewardTerm, ...]
    init_state: np.ndarray
    horizon: int
    discount: float = 1.0
    invariants: tuple[Invariant, ...] = ()
    max_nondef_actions: int = 1
    metadata: dict[str, str] = field(default_factory=dict)
    value_names: tuple[tuple[str, ...], ...] = ()
    legality: tuple[Legality, ...] = ()
    intermediates: tuple[Transition, ...] = ()
    intermediate_names: tuple[str, ...] = ()
    intermediate_kinds: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "action_fluents", tuple(self.action_fluents))
        object.__setattr__(self, "cardinality", _frozen(self.cardinality, np.int64))
        actions = np.asarray(self.actions, dtype=bool)
        if actions.ndim != 2 or actions.shape[1] != len(self.action_fluents):
            raise MDPError(f"actions must have shape (N_a, {len(self.action_fluents)}), got {actions.shape}")
        object.__setattr__(self, "actions", _frozen(actions, bool))
        object.__setattr__(self, "init_state", _frozen(self.init_state, np.int64))
        object.__setattr__(self, "transitions", tuple(self.transitions))
        object.__setattr__(self, "rewards", tuple(self.rewards))
        object.__setattr__(self, "invariants", tuple(self.invariants))
        object.__setattr__(self, "legality", tuple(self.legality))
        object.__setattr__(self, "horizon", int(self.horizon))
        object.__setattr__(self, "discount", float(self.discount))
        object.__setattr__(self, "max_nondef_actions", int(self.max_nondef_actions))
        object.__setattr__(self, "metadata", dict(sorted(self.metadata.items())))
        names = tuple(tuple(str(v) for v in values) for values in self.value_names)
        object.__setattr__(self, "value_names", names if any(names) else ())
        object.__setattr__(self, "intermediates", tuple(self.intermediates))
        object.__setattr__(self, "intermediate_names", tuple(str(x) for x in self.intermediate_names))
        kinds = tuple(str(k) for k in self.intermediate_kinds) or ("decomposition",) * len(self.intermediates)
        object.__setattr__(self, "intermediate_kinds", kinds)

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        """Number of state variables."""
        return len(self.state_names)

    @property
    def n_actions(self) -> int:
        """Number of legal flat joint actions (N_a)."""
        return int(self.actions.shape[0])

    @property
    def n_intermediates(self) -> int:
        """Number of intermediate variables (m); intermediate ``j`` is variable ``n + j``."""
        return len(self.intermediates)

    @cached_property
    def extended_cardinality(self) -> np.ndarray:
        """The cardinalities of the state variables and then the intermediates: ``(n + m,)`` int."""
        out = np.concatenate([self.cardinality, [int(t.table.shape[-1]) for t in self.intermediates]]).astype(np.int64)
        out.setflags(write=False)
        return out

    def state_ancestors(self, parents: tuple[int, ...]) -> tuple[int, ...]:
        """The state variables that ``parents`` (indices of the extended state) read, directly or through
        intermediates: sorted, each ``< n``."""
        n, found, stack = self.n_states, set(), list(parents)
        while stack:
            p = stack.pop()
            if p < n:
                found.add(p)
            else:
                stack.extend(self.intermediates[p - n].parents)
        return tuple(sorted(found))

    def intermediate_ancestors(self, parents: tuple[int, ...]) -> set[int]:
        """The intermediates (indices ``>= n`` of the extended state) that ``parents`` read, directly or through
        other intermediates."""
        n, found, stack = self.n_states, set(), [p for p in parents if p >= self.n_states]
        while stack:
            v = stack.pop()
            if v not in found:
                found.add(v)
                stack.extend(p for p in self.intermediates[v - n].parents if p >= n)
        return found

    @property
    def max_parents(self) -> int:
        return max((len(t.parents) for t in self.transitions), default=0)

    @property
    def cpt_entries(self) -> int:
        return int(sum(t.table.size for t in self.transitions))

    def value_name(self, variable: int, value: int) -> str:
        """How RDDL writes value ``value`` of state variable ``variable``: ``true``/``false`` for a boolean, the enum
        value (``@high``) or object (``c1``) otherwise."""
        names = self.value_names[variable] if self.value_names else ()
        if names:
            return names[int(value)]
        return "true" if int(value) else "false"

    def action_name(self, index: int) -> str:
        """Readable name of flat action ``index``: the true action fluents joined by '+', or 'noop'."""
        return action_label(self.action_fluents, self.actions[index])

    # ------------------------------------------------------------ evaluation
    def check_state(self, state: np.ndarray | list[int]) -> np.ndarray:
        """Return ``state`` as an int array ``(n,)``, or raise ``MDPError`` naming what is wrong."""
        arr = np.asarray(state)
        if arr.shape != (self.n_states,):
            raise MDPError(f"state has shape {arr.shape}, expected ({self.n_states},) for {self.name}")
        if arr.dtype == bool:
            arr = arr.astype(np.int64)
        if not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.equal(np.mod(arr, 1), 0)):
                raise MDPError(f"state of {self.name} has non-integer values")
            arr = arr.astype(np.int64)
        bad = np.flatnonzero((arr < 0) | (arr >= self.cardinality))
        if bad.size:
            i = int(bad[0])
            raise MDPError(
                f"state value {int(arr[i])} of {self.state_names[i]} is outside 0..{int(self.cardinality[i]) - 1}"
            )
        return arr.astype(np.int64)

    def check_action(self, action: int, state: np.ndarray | None = None) -> int:
        """Return ``action`` as an int, or raise ``MDPError`` if it is not a flat-action index or (given the validated
        ``state`` (n,)) it violates a state-dependent constraint there; the error names the action and the
        constraint."""
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise MDPError(f"action must be an integer index, got {action!r}")
        if not 0 <= int(action) < self.n_actions:
            raise MDPError(f"illegal action index {int(action)}: {self.name} has {self.n_actions} legal actions")
        if state is not None:
            for factor in self.legality:
                if not factor.allows(np.asarray(state)[None])[0, int(action)]:
                    shown = ", ".join(f"{self.state_names[p]}={self.value_name(p, state[p])}" for p in factor.parents)
                    raise MDPError(f"illegal action {self.action_name(int(action))} in this state of {self.name}: "
                                   f"it violates {factor.label} (where {shown or 'in every state'})")
        return int(action)

    def legal_mask(self, states: np.ndarray) -> np.ndarray:
        """Which flat actions are legal in ``states``: (N_a,) bool for one state (n,), (B, N_a) for a batch (B, n)."""
        arr = np.asarray(states, dtype=np.int64)
        mask = legal_mask_of(self.legality, self.n_actions, arr.reshape(-1, self.n_states))
        return mask[0] if arr.ndim == 1 else mask

    def default_action(self, state: np.ndarray) -> int:
        """What plays noop in ``state`` (n,): row 0 when it is legal there, else the first legal row; ``MDPError``
        when no action is legal (the domain has a dead end)."""
        return default_action_of(self.legality, self.n_actions, state)

    @cached_property
    def stacked_transitions(self) -> StackedTables:
        """Every transition table stacked for one-gather lookups (built on first use)."""
        from planner.dynamics import StackedTables

        return StackedTables.build(self.transitions, self.n_states + self.n_intermediates, self.n_actions,
                                   self.extended_cardinality, True)

    @cached_property
    def stacked_intermediates(self) -> StackedTables:
        """Every intermediate's table stacked like ``stacked_transitions`` (parents index the extended state)."""
        from planner.dynamics import StackedTables

        return StackedTables.build(self.intermediates, self.n_states + self.n_intermediates, self.n_actions,
                                   self.extended_cardinality, True)

    def evaluate_intermediates(self, state: np.ndarray, action: int, uniforms: np.ndarray | None = None) -> np.ndarray:
        """The extended state ``(n + m,)`` of ``state`` (n,) under flat ``action``: the state, then every
        intermediate in index order. A deterministic row gives its value; a stochastic one takes the value ``v``
        with ``cdf[v-1] <= uniforms[j] < cdf[v]`` (``uniforms`` (m,) in [0, 1), required when a row is stochastic)."""
        n, m = self.n_states, self.n_intermediates
        extended = np.zeros(n + m + 1, dtype=np.int64)  # the last slot: the constant 0 that padded parents read
        extended[:n] = state
        if not m:
            return extended[:n]
        tables = self.stacked_intermediates
        for j in range(m):
            row = tables.values[tables.offsets[j] + int(extended[tables.parent_index[j]] @ tables.strides[j])
                                + tables.class_of[j, int(action)]]
            top = int(np.argmax(row))
            if row[top] >= 1.0 - _PROB_TOL:
                extended[n + j] = top
            elif uniforms is None:
                raise MDPError(f"intermediate {self.intermediate_names[j]} of {self.name} is stochastic here; "
                               "its value needs a uniform")
            else:
                card = int(self.extended_cardinality[n + j])
                extended[n + j] = min(int((uniforms[j] >= np.cumsum(row)).sum()), card - 1)
        return extended[:-1]

    @cached_property
    def stacked_rewards(self) -> StackedTables:
        """Every reward table stacked for one-gather lookups (built on first use)."""
        from planner.dynamics import StackedTables

        return StackedTables.build(self.rewards, self.n_states + self.n_intermediates, self.n_actions,
                                   self.extended_cardinality, False)

    def extend_states(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The extended states ``(B, n + m)`` of ``states`` (B, n) under the flat ``actions`` (B,), for deterministic
        intermediates (``MDPError`` when a row reached is stochastic)."""
        n, states = self.n_states, np.asarray(states, dtype=np.int64)
        out = np.zeros((states.shape[0], n + self.n_intermediates), dtype=np.int64)
        out[:, :n] = states
        for j, tr in enumerate(self.intermediates):
            rows = tr.table[tuple(out[:, p] for p in tr.parents) + (tr.action_class[np.asarray(actions)],)]
            if not np.all(rows.max(axis=-1, initial=0.0) >= 1.0 - _PROB_TOL):
                raise MDPError(f"intermediate {self.intermediate_names[j]} of {self.name} is stochastic")
            out[:, n + j] = rows.argmax(axis=-1)
        return out

    def reward(self, state: np.ndarray, action: int) -> float:
        """R(s, a): the sum of the reward terms on the current state (n,) and flat action."""
        return float(self.stacked_rewards.lookup(self._extended(state, action), int(action)).sum())

    def next_distributions(self, state: np.ndarray, action: int) -> np.ndarray:
        """``P(x'_i = v | state, action)`` for every variable: shape (n, max cardinality), zero-padded. ``state`` is
        (n,), or the extended state (n + m,) of ``evaluate_intermediates`` (needed when an intermediate is
        stochastic)."""
        return self.stacked_transitions.lookup(self._extended(state, action), int(action))

    def _extended(self, state: np.ndarray, action: int) -> np.ndarray:
        """``state`` (n,) or (n + m,) as the extended state (n + m,) of (state, action)."""
        state = np.asarray(state)
        if not self.intermediates or state.shape[0] == self.n_states + self.n_intermediates:
            return state
        return self.evaluate_intermediates(state, action)

    # ------------------------------------------------------------- validation
    def validate(self) -> FactoredMDP:
        """Check shapes, probabilities, action classes and the noop row; raise ``MDPError``. Returns self."""
        n, n_a = self.n_states, self.n_actions
        problems: list[str] = []
        if len(set(self.state_names)) != n:
            problems.append("state names are not unique")
        if self.cardinality.shape != (n,) or np.any(self.cardinality < 2):
            problems.append("cardinality must have one entry >= 2 per state variable")
        if n_a == 0:
            problems.append("there are no legal actions")
        elif self.actions[0].any() and not self.actions.any(axis=1).all():
            problems.append("row 0 of actions must be noop (all false) when noop is a candidate")
        if len({tuple(row) for row in self.actions.tolist()}) != n_a:
            problems.append("flat actions are not unique")
        if int(self.actions.sum(axis=1).max(initial=0)) > self.max_nondef_actions:
            problems.append("a flat action sets more fluents than max_nondef_actions")
        if len(self.transitions) != n:
            problems.append(f"{len(self.transitions)} transitions for {n} state variables")
        if self.init_state.shape != (n,):
            problems.append("init_state has the wrong shape")
        elif np.any((self.init_state < 0) | (self.init_state >= self.cardinality)):
            problems.append("init_state has out-of-range values")
        if self.horizon < 1:
            problems.append("horizon must be >= 1")
        if self.value_names and (len(self.value_names) != n or any(
                names and len(names) != int(card)
                for names, card in zip(self.value_names, self.cardinality, strict=True))):
            problems.append("value_names must have one tuple per state variable, () or one name per value")
        problems += self._check_intermediates(n_a)
        n_all = n + self.n_intermediates
        for i, tr in enumerate(self.transitions):
            problems += self._check_table(f"transition of {self.state_names[i]}", tr.parents, tr.action_class,
                                          tr.table.shape[:-1], n_a, n_all)
            if tr.table.shape[-1:] != (int(self.cardinality[i]),):
                problems.append(f"transition of {self.state_names[i]}: last axis must be its cardinality")
            if np.any(tr.table < -_PROB_TOL) or np.any(tr.table > 1 + _PROB_TOL) or not np.all(np.isfinite(tr.table)):
                problems.append(f"transition of {self.state_names[i]}: probabilities outside [0, 1]")
            elif not np.allclose(tr.table.sum(axis=-1), 1.0, atol=1e-9):
                problems.append(f"transition of {self.state_names[i]}: probabilities do not sum to 1")
        for r, term in enumerate(self.rewards):
            problems += self._check_table(f"reward term {r}", term.parents, term.action_class, term.table.shape, n_a,
                                          n_all)
            if not np.all(np.isfinite(term.table)):
                problems.append(f"reward term {r}: non-finite values")
        for inv in self.invariants:
            if inv.kind not in INVARIANT_KINDS:
                problems.append(f"invariant kind {inv.kind!r} is not one of {INVARIANT_KINDS}")
            if not inv.members or any(not 0 <= m < n or self.cardinality[m] != 2 for m in inv.members):
                problems.append(f"invariant {inv.kind} has members that are not boolean state variables")
        for j, factor in enumerate(self.legality):
            problems += self._check_table(f"legality factor {j}", factor.parents, factor.action_class,
                                          factor.table.shape, n_a)
        if problems:
            raise MDPError(f"invalid FactoredMDP {self.name!r}: " + "; ".join(problems))
        return self

    def _check_intermediates(self, n_a: int) -> list[str]:
        """The problems of the intermediates: names, kinds, parents earlier in index order, distributions."""
        n, m = self.n_states, self.n_intermediates
        problems = []
        if len(self.intermediate_names) != m or len(self.intermediate_kinds) != m:
            return [f"{m} intermediates need {m} names and kinds"]
        if len(set(self.intermediate_names) | set(self.state_names)) != n + m:
            problems.append("intermediate names are not unique among the variables")
        for j, (tr, name, kind) in enumerate(zip(self.intermediates, self.intermediate_names, self.intermediate_kinds,
                                                 strict=True)):
            what = f"intermediate {name}"
            if kind not in INTERMEDIATE_KINDS:
                problems.append(f"{what}: kind {kind!r} is not one of {INTERMEDIATE_KINDS}")
            if tr.table.shape[-1] < 2:
                problems.append(f"{what}: cardinality must be >= 2")
            problems += self._check_table(what, tr.parents, tr.action_class, tr.table.shape[:-1], n_a, n + j)
            if np.any(tr.table < -_PROB_TOL) or np.any(tr.table > 1 + _PROB_TOL) or not np.all(np.isfinite(tr.table)):
                problems.append(f"{what}: probabilities outside [0, 1]")
            elif not np.allclose(tr.table.sum(axis=-1), 1.0, atol=1e-9):
                problems.append(f"{what}: probabilities do not sum to 1")
            elif kind == "decomposition" and not np.all(tr.table.max(axis=-1) >= 1.0 - _PROB_TOL):
                problems.append(f"{what}: a decomposition intermediate must be deterministic (one-hot rows)")
        return problems

    def _check_table(self, what: str, parents: tuple[int, ...], action_class: np.ndarray,
                     shape: tuple[int, ...], n_a: int, n_parents: int | None = None) -> list[str]:
        """The problems of one table whose parents must be distinct variables below ``n_parents`` (default: the
        state variables)."""
        problems = []
        limit = self.n_states if n_parents is None else n_parents
        if any(not 0 <= p < limit for p in parents) or len(set(parents)) != len(parents):
            kind = "state indices" if limit == self.n_states else f"variable indices below {limit}"
            return [f"{what}: parents must be distinct {kind}"]
        cards = self.extended_cardinality if limit > self.n_states else self.cardinality
        expected = tuple(int(cards[p]) for p in parents)
        if tuple(shape[:-1]) != expected:
            problems.append(f"{what}: parent axes {tuple(shape[:-1])} do not match cardinalities {expected}")
        if action_class.shape != (n_a,):
            problems.append(f"{what}: action_class must have one entry per flat action")
        elif action_class.min(initial=0) < 0 or action_class.max(initial=0) >= shape[-1]:
            problems.append(f"{what}: action_class indexes a missing class")
        elif len(np.unique(action_class)) != shape[-1]:
            problems.append(f"{what}: some action classes are unused")
        return problems

    # ---------------------------------------------------------------- storage
    def save(self, path: str | Path | IO[bytes]) -> None:
        """Write a byte-deterministic ``.npz`` file (fixed zip timestamps, sorted keys)."""
        arrays: dict[str, np.ndarray] = {
            "cardinality": np.asarray(self.cardinality),
            "actions": np.asarray(self.actions),
            "init_state": np.asarray(self.init_state),
        }
        for i, tr in enumerate(self.transitions):
            arrays[f"t{i}_parents"] = np.asarray(tr.parents, dtype=np.int64)
            arrays[f"t{i}_class"] = np.asarray(tr.action_class)
            arrays[f"t{i}_table"] = np.asarray(tr.table)
        for r, term in enumerate(self.rewards):
            arrays[f"r{r}_parents"] = np.asarray(term.parents, dtype=np.int64)
            arrays[f"r{r}_class"] = np.asarray(term.action_class)
            arrays[f"r{r}_table"] = np.asarray(term.table)
        for j, tr in enumerate(self.intermediates):
            arrays[f"y{j}_parents"] = np.asarray(tr.parents, dtype=np.int64)
            arrays[f"y{j}_class"] = np.asarray(tr.action_class)
            arrays[f"y{j}_table"] = np.asarray(tr.table)
        for j, factor in enumerate(self.legality):
            arrays[f"l{j}_parents"] = np.asarray(factor.parents, dtype=np.int64)
            arrays[f"l{j}_class"] = np.asarray(factor.action_class)
            arrays[f"l{j}_table"] = np.asarray(factor.table)
        version = VALUE_NAMES_VERSION if self.value_names else FORMAT_VERSION
        version = LEGALITY_VERSION if self.legality else version
        header: dict[str, object] = {
            "format_version": INTERMEDIATES_VERSION if self.intermediates else version,
            "name": self.name,
            "domain": self.domain,
            "state_names": list(self.state_names),
            "action_fluents": list(self.action_fluents),
            "horizon": self.horizon,
            "discount": self.discount,
            "max_nondef_actions": self.max_nondef_actions,
            "n_rewards": len(self.rewards),
            "reward_labels": [t.label for t in self.rewards],
            "invariants": [[inv.kind, list(inv.members)] for inv in self.invariants],
            "metadata": self.metadata,
        }
        if self.value_names:
            header["value_names"] = [list(names) for names in self.value_names]
        if self.legality:
            header["legality_labels"] = [factor.label for factor in self.legality]
        if self.intermediates:
            header["intermediate_names"] = list(self.intermediate_names)
            header["intermediate_kinds"] = list(self.intermediate_kinds)
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(zipfile.ZipInfo("header.json", _ZIP_DATE),
                        json.dumps(header, sort_keys=True).encode(), compress_type=zipfile.ZIP_DEFLATED)
            for key in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
                zf.writestr(zipfile.ZipInfo(f"{key}.npy", _ZIP_DATE), buf.getvalue(),
                            compress_type=zipfile.ZIP_DEFLATED)

    @classmethod
    def load(cls, path: str | Path | IO[bytes]) -> FactoredMDP:
        """Read a file written by ``save``; raise ``MDPError`` on a wrong format version or a damaged file."""
        try:
            with zipfile.ZipFile(path) as zf:
                header = json.loads(zf.read("header.json"))
                if header.get("format_version") not in READABLE_VERSIONS:
                    raise MDPError(f"{path}: format version {header.get('format_version')} is not one of "
                                   f"{READABLE_VERSIONS}; recompile the instance")
                arrays = {name[:-4]: np.lib.format.read_array(io.BytesIO(zf.read(name)), allow_pickle=False)
                          for name in zf.namelist() if name.endswith(".npy")}
        except (OSError, zipfile.BadZipFile, KeyError, json.JSONDecodeError, ValueError) as exc:
            if isinstance(exc, MDPError):
                raise
            raise MDPError(f"{path}: not a FactoredMDP file ({exc})") from exc
        n = len(header["state_names"])
        transitions = tuple(Transition(tuple(arrays[f"t{i}_parents"]), arrays[f"t{i}_class"], arrays[f"t{i}_table"])
                            for i in range(n))
        rewards = tuple(RewardTerm(tuple(arrays[f"r{r}_parents"]), arrays[f"r{r}_class"], arrays[f"r{r}_table"],
                                   header["reward_labels"][r]) for r in range(header["n_rewards"]))
        legality = tuple(Legality(tuple(arrays[f"l{j}_parents"]), arrays[f"l{j}_class"], arrays[f"l{j}_table"], label)
                         for j, label in enumerate(header.get("legality_labels", ())))
        intermediates = tuple(Transition(tuple(arrays[f"y{j}_parents"]), arrays[f"y{j}_class"], arrays[f"y{j}_table"])
                              for j in range(len(header.get("intermediate_names", ()))))
        return cls(
            name=header["name"], domain=header["domain"], state_names=tuple(header["state_names"]),
            cardinality=arrays["cardinality"], action_fluents=tuple(header["action_fluents"]),
            actions=arrays["actions"], transitions=transitions, rewards=rewards, init_state=arrays["init_state"],
            horizon=header["horizon"], discount=header["discount"],
            invariants=tuple(Invariant(kind, tuple(members)) for kind, members in header["invariants"]),
            max_nondef_actions=header["max_nondef_actions"], metadata=header["metadata"],
            value_names=tuple(tuple(names) for names in header.get("value_names", ())), legality=legality,
            intermediates=intermediates, intermediate_names=tuple(header.get("intermediate_names", ())),
            intermediate_kinds=tuple(header.get("intermediate_kinds", ())),
        ).validate()
