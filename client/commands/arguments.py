"""Arguments shared by the commands: ``--agent``, ``--lookahead``, ``--option KEY=VALUE``, an instance given by name,
as a compiled ``.npz`` or as a domain file and an instance file, and the
checks of numeric arguments that run before anything is created or contacted."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from planner.errors import UsageError

if TYPE_CHECKING:
    from client.results.instances import InstanceRef
    from planner.mdp import FactoredMDP

INSTANCE_METAVAR = "NAME | FILE.npz | DOMAIN.rddl INSTANCE.rddl"


def add_agent_arguments(p: argparse.ArgumentParser, default_agent: str | None) -> None:
    """The agent selection arguments shared by every command that builds an agent."""
    default = f"default {default_agent}" if default_agent else "default: the daemon's default agent"
    p.add_argument("--agent", default=default_agent, help=f"agent name ({default}; see 'ippc agents')")
    add_preset_argument(p)
    p.add_argument("--lookahead", type=int, help="lookahead in decisions (planners only)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="agent option (repeatable)")


def add_preset_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", metavar="NAME", help="a named configuration, an agent and its options, instead of "
                   "--agent (e.g. competition; see 'ippc agents'); --option values override its options")


def local_agent(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """``selected_agent`` for commands that build the agent here (so one must be named)."""
    agent, options = selected_agent(args)
    if agent is None:
        raise UsageError("give --agent or --preset")
    return agent, options


def selected_agent(args: argparse.Namespace) -> tuple[str | None, dict[str, Any]]:
    """The agent (None: the daemon's default) and its options: ``--preset`` resolved to its agent and options
    (overridden by ``--option``), else ``--agent`` with the ``--option`` values."""
    options = agent_options(args)
    preset = getattr(args, "preset", None)
    if not preset:
        return args.agent, options
    from planner.agents import resolve_agent

    return resolve_agent(check_preset(preset), options)


def check_preset(name: str) -> str:
    """``name`` when it names a preset (``planner.agents.PRESETS``), else a ``UsageError`` listing the presets."""
    from planner.agents import PRESETS

    if name not in PRESETS:
        raise UsageError(f"--preset {name!r}: presets are {', '.join(sorted(PRESETS)) or 'none'}")
    return name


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


def add_instance_argument(p: argparse.ArgumentParser, served: str = "") -> None:
    """The positional instance of a command (``resolve``/``load_instance`` read it): one shipped instance name, a
    compiled ``.npz`` file, or a domain file and an instance file, as ``ippc compile`` takes them."""
    p.add_argument("instance", nargs="+", metavar=INSTANCE_METAVAR,
                   help="a shipped instance name, a compiled .npz file, or a domain file and an instance file" + served)


def resolve(tokens: Sequence[str]) -> InstanceRef:
    """The instance the positional arguments name (``client.results.instances.resolve_instance``)."""
    from client.results.instances import resolve_instance

    return resolve_instance(tokens)


def load_instance(tokens: Sequence[str]) -> FactoredMDP:
    """The FactoredMDP of the positional instance arguments: compiled from a name or RDDL files, or loaded."""
    from client.results.instances import load_mdp

    return load_mdp(resolve(tokens))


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
