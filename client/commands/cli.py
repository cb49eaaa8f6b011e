"""The ``ippc`` console script. Each group of subcommands lives in its own ``client/commands/*.py``
module with ``register(subparsers)``; heavy imports happen inside the command functions, so ``ippc list`` stays fast.

Exit status: 0 success (also a competition session that the server's time limit ended with its ``session-end``);
1 a run that started but failed (an evaluation with failed episodes, ``ippc play``
episodes whose agent failed a decision, a replay mismatch, a competition session cut
short after it opened, no live planner daemon for ``ippc planners``); 2 a user error: every ``IPPCError`` (bad RDDL,
unknown instance or agent, bad option or argument, unusable store, no daemon answering, a competition server that
cannot be reached or refuses the session, ...) and every ``OSError`` (a file that cannot be read or written) print
one ``ippc: error: ...`` line; argparse's usage errors also exit 2; 130 interrupted. A traceback is shown only with
``--debug`` (and for bugs). Arguments are checked before anything is created or contacted (a store, a daemon, a
competition session), and no command replaces a file of another kind than the one it writes.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from planner.errors import IPPCError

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
    "client.commands.runs",
    "client.commands.compete",
    "client.commands.host",
)


def os_error_message(exc: OSError) -> str:
    """One line for a failed file operation: the path and the reason (``results/x.sqlite: Permission denied``)."""
    if exc.filename is None:
        return str(exc)
    where = f"{exc.filename} -> {exc.filename2}" if exc.filename2 is not None else str(exc.filename)
    return f"{where}: {exc.strerror or exc}"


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
    except IPPCError as exc:
        if args.debug:
            raise
        print(f"ippc: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if args.debug:
            raise
        print(f"ippc: error: {os_error_message(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
