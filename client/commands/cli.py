"""The ``ippc`` console script. Each group of subcommands lives in its own ``client/commands/*.py``
module with ``register(subparsers)``; heavy imports happen inside the command functions, so ``ippc list`` stays fast.

Known user errors (bad RDDL, unknown instance, bad option, ...) print one ``ippc: error: ...`` line and exit 2;
a traceback is shown only with ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# The planners multiply many small matrices: BLAS threads only add contention on top of the process-level
# parallelism (worker pools, --workers). Set before numpy is imported; spawned workers inherit it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

COMMAND_MODULES = (
    "client.commands.rddl",
    "client.commands.agents",
    "client.commands.demo",
    "client.commands.serve",
    "client.commands.play",
    "client.commands.evaluate",
    "client.commands.compete",
)


def user_error_types() -> tuple[type[BaseException], ...]:
    """Exception types whose message is meant for the user (no traceback)."""
    from planner.agents.base import AgentError
    from planner.mdp import MDPError
    from planner.rddl.catalog import UnknownInstanceError

    types: list[type[BaseException]] = [AgentError, MDPError, UnknownInstanceError, FileNotFoundError, ValueError]
    try:
        from planner.rddl import RDDLError
        types.append(RDDLError)
    except ImportError:
        pass
    from client.daemon.session import PlannerError, PlannerUnavailable
    types += [PlannerError, PlannerUnavailable]
    return tuple(types)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ippc", description="IPPC planning server and tools")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("ippc: interrupted", file=sys.stderr)
        return 130
    except user_error_types() as exc:
        if args.debug:
            raise
        print(f"ippc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
