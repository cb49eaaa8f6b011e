"""The instances ``ippc host`` serves: each compiled once, with what a session needs to speak rddlsim about it.

``HostedInstance`` holds the MDP, the store's record of it, the task text rddlsim sends in ``session-init`` (the
domain file, a blank line, the instance file, a final newline: byte for byte what rddlsim sent for
``sysadmin_inst_mdp__1``), the bare name and arguments of every state variable for the turns, and ``resolve``, which
turns a client's ``actions`` into a flat action index as rddlsim reads them.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass

import numpy as np

from client.rddlsim.host_messages import ActionAssignment
from client.rddlsim.protocol import ProtocolError
from client.results.instances import InstanceRef, instance_record, load_mdp
from client.results.store import InstanceRecord
from planner.errors import UsageError
from planner.mdp import FactoredMDP, MDPError
from planner.rddl import naming


@dataclass(frozen=True)
class ResolvedAction:
    """A client's actions read as rddlsim reads them: ``index`` is the flat action (None when the assignment is
    illegal: ``illegal`` says why, in rddlsim's words); ``ignored`` lists the assignments rddlsim silently drops
    (a known action fluent with unknown objects or the wrong number of arguments)."""

    index: int | None
    true_fluents: tuple[str, ...]
    illegal: str | None = None
    ignored: tuple[str, ...] = ()


@dataclass(frozen=True)
class HostedInstance:
    """One served instance. ``fluents[i]``: the bare name and arguments of state variable ``i`` (``running``,
    ``("c1",)``); ``action_columns``: ground action fluent (bare name, arguments) -> column of ``mdp.actions``."""

    name: str
    mdp: FactoredMDP
    record: InstanceRecord
    task_base64: str
    fluents: tuple[tuple[str, tuple[str, ...]], ...]
    action_columns: dict[tuple[str, tuple[str, ...]], int]
    action_names: frozenset[str]
    flat_index: dict[bytes, int]

    def observed(self, state: np.ndarray) -> list[tuple[str, tuple[str, ...], str]]:
        """The turn's observed fluents for ``state`` (n,): every ground state fluent with ``true``/``false``, or an
        enum-valued one with its value's name as rddlsim writes it (``@east``)."""
        named = self.mdp.value_names or ((),) * len(self.fluents)
        return [(name, args, values[value] if values else "true" if value else "false")
                for (name, args), value, values in zip(self.fluents, state.tolist(), named, strict=True)]

    def resolve(self, assignments: list[ActionAssignment], where: str) -> ResolvedAction:
        """The flat action of ``assignments``. An unknown action fluent name is a ``ProtocolError`` (rddlsim fails
        on it with a NullPointerException and drops the session); an action set to false keeps its default."""
        row = np.zeros(len(self.mdp.action_fluents), dtype=bool)
        ignored: list[str] = []
        for a in assignments:
            if a.name not in self.action_names:
                raise ProtocolError(f"the client set action fluent {a.name!r}, which {self.name} does not have "
                                    f"(its action fluents: {', '.join(sorted(self.action_names))})", where)
            column = self.action_columns.get((a.name, a.args))
            if column is None:
                self._check_enum_args(a, where)
                ignored.append(naming.ground_name(a.name, a.args))
            elif a.value:
                row[column] = True
        true = tuple(f for f, on in zip(self.mdp.action_fluents, row, strict=True) if on)
        index = self.flat_index.get(row.tobytes())
        if index is not None:
            return ResolvedAction(index, true, None, tuple(ignored))
        limit = self.mdp.max_nondef_actions
        why = (f"Number of non-default actions ({len(true)}) exceeds limit ({limit})" if len(true) > limit
               else "the actions violate the state-action constraints")
        return ResolvedAction(None, true, why, tuple(ignored))

    def _check_enum_args(self, a: ActionAssignment, where: str) -> None:
        """A ``ProtocolError`` if an argument of ``a`` is an enum value (``@...``) that its position of the action
        fluent never takes (an unknown object is ignored, as rddlsim ignores it; an unknown enum value is refused)."""
        for position, arg in enumerate(a.args):
            if not arg.startswith("@"):
                continue
            taken = sorted({args[position] for name, args in self.action_columns
                            if name == a.name and len(args) == len(a.args)})
            if taken and arg not in taken:
                raise ProtocolError(f"the client set action {naming.ground_name(a.name, a.args)}: {arg} is not a "
                                    f"value of argument {position + 1} of {a.name} (its values: {', '.join(taken)})",
                                    where)

    def legal_in(self, state: np.ndarray, action: ResolvedAction) -> ResolvedAction:
        """``action`` as played in ``state`` (n,): illegal (``index`` None) when it violates a state-dependent
        precondition there, ``illegal`` naming the constraint."""
        if action.index is None or not self.mdp.legality:
            return action
        try:
            self.mdp.check_action(action.index, state)
        except MDPError as exc:
            return ResolvedAction(None, action.true_fluents, str(exc), action.ignored)
        return action


def task_text(name: str) -> str:
    """The task of a shipped instance as rddlsim sends it (before base64)."""
    from planner.rddl import catalog

    files = catalog.find(name)
    return (files.domain_path.read_text(encoding="utf-8") + "\n\n"
            + files.instance_path.read_text(encoding="utf-8") + "\n")


def host_instance(ref: InstanceRef) -> HostedInstance:
    """Compile a shipped instance for hosting (``UsageError`` for a compiled ``.npz``: it has no RDDL text to send,
    or a task with multi-valued state variables that have no value names: rddlsim clients read booleans and enum
    values by name)."""
    if ref.is_file:
        raise UsageError(f"{ref.source}: ippc host serves shipped instances (it sends their RDDL text to the "
                         "client); a compiled .npz has none")
    mdp = load_mdp(ref)
    named = mdp.value_names or ((),) * mdp.n_states
    if any(int(c) != 2 and not names for c, names in zip(mdp.cardinality, named, strict=True)):
        raise UsageError(f"{ref.source} has multi-valued state variables without value names; rddlsim clients see "
                         "boolean and enum-valued fluents")
    fluents = tuple(naming.split_ground_name(n) for n in mdp.state_names)
    columns = {naming.split_ground_name(f): j for j, f in enumerate(mdp.action_fluents)}
    flat = {np.asarray(row, dtype=bool).tobytes(): k for k, row in enumerate(mdp.actions)}
    encoded = base64.b64encode(task_text(ref.source).encode("utf-8")).decode("ascii")
    return HostedInstance(ref.source, mdp, instance_record(ref, mdp), encoded, fluents, columns,
                          frozenset(name for name, _ in columns), flat)
