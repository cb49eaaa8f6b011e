"""A small instance compiled with a low per-table limit, so that the decomposition into intermediates kicks in where
the default limit compiles it whole (tests only): the pair (decomposed, whole) of the same instance."""

from __future__ import annotations

import dataclasses
from functools import cache

from planner.mdp import FactoredMDP
from planner.rddl import catalog, read_rddl
from planner.rddl.compile import compile_mdp
from planner.rddl.ground import ground
from planner.rddl.invariants import find_invariants
from planner.rddl.parse import parse

SMALL_TIREWORLD = "ippc2014/triangle_tireworld:1"
LOW_LIMIT = 1 << 11  # below the grid of hasspare on instance 1, above every other table's


@cache
def compiled_with_limit(name: str, max_table_entries: int) -> FactoredMDP:
    """``name`` compiled like ``compile_files`` does, with ``max_table_entries`` as the per-table limit."""
    files = catalog.find(name)
    parsed = parse(read_rddl(files.domain_path), read_rddl(files.instance_path), str(files.domain_path),
                   str(files.instance_path))
    task = ground(parsed)
    mdp = compile_mdp(task, max_table_entries=max_table_entries)
    return dataclasses.replace(mdp, invariants=find_invariants(mdp, task.declared_invariants)).validate()
