"""Arguments shared by the commands: ``--agent``, ``--lookahead``, ``--option KEY=VALUE``, an instance given by name
or as a compiled ``.npz``, and the checks of numeric arguments that run before anything is created or contacted."""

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


def require_positive(value: float | None, flag: str) -> None:
    """``UsageError`` unless ``value`` (seconds, a budget) is None or a positive number."""
    if value is not None and not value > 0:
        raise UsageError(f"{flag} must be positive, got {value:g}")


def require_at_least(value: int, minimum: int, flag: str) -> None:
    """``UsageError`` unless the count ``value`` is at least ``minimum``."""
    if value < minimum:
        raise UsageError(f"{flag} must be at least {minimum}, got {value}")


def check_lookahead(options: dict[str, Any], mdp: FactoredMDP) -> None:
    """Refuse a ``--lookahead`` longer than the instance's horizon: planners truncate the lookahead to the steps left,
    so a longer one only looks like a request for more planning than any decision of the episode can use."""
    lookahead = options.get("lookahead")
    if isinstance(lookahead, int) and lookahead > mdp.horizon:
        raise UsageError(f"--lookahead {lookahead} is longer than the horizon of {mdp.name} ({mdp.horizon} "
                         f"decisions); give at most {mdp.horizon}")
