"""Arguments shared by the commands that build an agent or load an instance: ``--agent``, ``--lookahead``,
``--option KEY=VALUE``, and an instance given by name or as a compiled ``.npz``."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP


def add_agent_arguments(p: argparse.ArgumentParser, default_agent: str) -> None:
    """The agent selection arguments shared by every command that builds an agent."""
    p.add_argument("--agent", default=default_agent, help=f"agent name (default {default_agent}; see 'ippc agents')")
    p.add_argument("--lookahead", type=int, help="lookahead in decisions (planners only)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="agent option (repeatable)")


def agent_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--option key=value`` pairs (and ``--lookahead``) as a dict of strings, parsed later by the agent."""
    options: dict[str, Any] = {}
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--option {item!r}: expected KEY=VALUE")
        options[key.strip()] = value.strip()
    if getattr(args, "lookahead", None) is not None:
        options["lookahead"] = args.lookahead
    return options


def load_instance(source: str) -> FactoredMDP:
    """A shipped instance by name, or a FactoredMDP saved with ``ippc compile -o``."""
    from planner.mdp import FactoredMDP
    from planner.rddl import catalog

    if source.endswith(".npz"):
        return FactoredMDP.load(source)
    return catalog.load(source)
