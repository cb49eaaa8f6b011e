"""Size limits of a compilation, checked before the work they bound is done (the planner daemon compiles RDDL that
its clients send; the command line compiles without limits).

``check_parsed`` counts the instance's objects, its ground state and action fluents, and the entries of every
ground non-fluent table from the lifted AST alone: products of object counts, nothing is grounded. The compiler
checks the running total of CPT and reward-table entries before it tabulates each table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from planner.rddl.errors import RDDLError

if TYPE_CHECKING:
    from planner.rddl.parse import ParsedRDDL


class CompileLimitError(RDDLError):
    """The RDDL is valid but larger than a limit of this compilation; the message names the limit."""


@dataclass(frozen=True)
class CompileLimits:
    """``objects``: objects the instance lists; ``fluents``: ground state + action fluents; ``table_entries``: the
    entries evaluated to tabulate all CPTs and reward terms together (their grids over the parents the folded
    expressions read, before pruning), and the entries of any one ground non-fluent. ``None``: no limit.
    ``names`` maps each limit to the setting it comes from (e.g. the daemon's ``compile_max_objects``)."""

    objects: int | None = None
    fluents: int | None = None
    table_entries: int | None = None
    names: tuple[tuple[str, str], ...] = ()

    def exceeded(self, limit: str, what: str) -> CompileLimitError:
        """The error for ``what`` (a sentence fragment with the count) exceeding limit ``limit``."""
        setting = dict(self.names).get(limit, limit)
        return CompileLimitError(f"{what}; the limit is {getattr(self, limit)} ({setting})")


def object_counts(parsed: ParsedRDDL) -> dict[str, int]:
    """The number of objects (or enum values) of every type of the domain; 0 for an object type the instance does not
    list (the grounder reports that error)."""
    listed = {name: len(objs) for name, objs in (getattr(parsed.non_fluents, "objects", None) or [])}
    return {name: listed.get(name, 0) if value == "object" else len(value) for name, value in parsed.domain.types}


def check_parsed(parsed: ParsedRDDL, limits: CompileLimits) -> None:
    """Raise ``CompileLimitError`` if the instance has more objects, ground fluents or non-fluent table entries than
    ``limits`` allow."""
    counts = object_counts(parsed)
    listed = sum(len(objs) for _, objs in (getattr(parsed.non_fluents, "objects", None) or []))
    if limits.objects is not None and listed > limits.objects:
        raise limits.exceeded("objects", f"instance {parsed.instance.name} lists {listed} objects")
    fluents = 0
    for pvar in parsed.domain.pvariables:
        size = math.prod(counts.get(t, 0) for t in (pvar.param_types or []))
        if pvar.fluent_type in ("state-fluent", "action-fluent"):
            fluents += size
        elif limits.table_entries is not None and size > limits.table_entries:
            raise limits.exceeded("table_entries", f"non-fluent {pvar.name} has {size} ground entries")
    if limits.fluents is not None and fluents > limits.fluents:
        raise limits.exceeded("fluents", f"instance {parsed.instance.name} has {fluents} ground state and action "
                                         "fluents")
