"""RDDL front end: parse -> ground -> compile_mdp, and the catalog of shipped instances.

Public API: ``compile_files``, ``compile_text``, ``RDDLError``, ``UnsupportedFeatureError`` and ``ground_name``
(the naming rule of ground fluents). The parser library is imported only when something is compiled, so that
importing this package (e.g. for the catalog) stays cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from planner.rddl.errors import RDDLError, UnsupportedFeatureError
from planner.rddl.naming import ground_name

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP
    from planner.rddl.limits import CompileLimits

__all__ = ["RDDLError", "UnsupportedFeatureError", "compile_files", "compile_text", "ground_name", "read_rddl"]


def compile_text(domain_text: str, instance_text: str, source: str = "<text>",
                 limits: CompileLimits | None = None) -> FactoredMDP:
    """Compile RDDL given as text; errors name ``source`` (``<source>:domain`` / ``<source>:instance``).

    ``limits`` (``planner.rddl.limits``): refuse, before doing the work, instances with more objects, ground fluents
    or table entries (``CompileLimitError``).
    """
    return _pipeline(domain_text, instance_text, f"{source}:domain", f"{source}:instance", limits)


def read_rddl(path: str | Path) -> str:
    """The text of an RDDL file: UTF-8, else Latin-1 (some IPPC 2014 files have Latin-1 bytes in comments)."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise RDDLError(f"cannot read RDDL file: {exc}", str(path)) from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def compile_files(domain_path: str | Path, instance_path: str | Path) -> FactoredMDP:
    """Compile a domain file and an instance file (holding the non-fluents and instance blocks)."""
    return _pipeline(read_rddl(domain_path), read_rddl(instance_path), str(domain_path), str(instance_path))


def _pipeline(domain_text: str, instance_text: str, domain_name: str, instance_name: str,
              limits: CompileLimits | None = None) -> FactoredMDP:
    """parse -> (check the limits) -> ground -> compile_mdp -> find_invariants."""
    import dataclasses

    from planner.rddl.compile import compile_mdp
    from planner.rddl.ground import ground
    from planner.rddl.invariants import find_invariants
    from planner.rddl.limits import check_parsed
    from planner.rddl.parse import parse

    parsed = parse(domain_text, instance_text, domain_name, instance_name)
    if limits is not None:
        check_parsed(parsed, limits)
    task = ground(parsed)
    mdp = compile_mdp(task, limits)
    return dataclasses.replace(mdp, invariants=find_invariants(mdp, task.declared_invariants)).validate()
