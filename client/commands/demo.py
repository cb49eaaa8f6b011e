"""``ippc demo``: the main job on the shipped data (what ``make demo`` runs).

Compiles the instance and prints its structure, then evaluates vbp, vilp, noop and random through a planner daemon
started on loopback (``ippc evaluate`` starts and stops it), stores the episodes in SQLite, verifies one stored
episode by replay and prints the leaderboard. Rerunning resumes: finished episodes are kept, not replayed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

DEMO_AGENTS = "vbp,vilp,noop,random"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="compile an instance, evaluate agents through a local daemon, leaderboard")
    p.add_argument("--instance", default="sysadmin_inst_mdp__1", help="shipped instance (default sysadmin_inst_mdp__1)")
    p.add_argument("--episodes", type=int, default=5, help="episodes per agent (default 5)")
    p.add_argument("--lookahead", default="4", help="lookahead(s) of the planners (default 4)")
    p.add_argument("--db", type=Path, default=Path("results/demo.sqlite"), help="results store (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("results/demo"), help="leaderboard files (default %(default)s)")
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from client.commands.cli import main
    from client.commands.rddl import describe
    from planner.rddl import catalog

    start = time.perf_counter()
    mdp = catalog.load(args.instance)
    print(describe(mdp, time.perf_counter() - start), flush=True)
    args.db.parent.mkdir(parents=True, exist_ok=True)
    print(f"\n== evaluating {DEMO_AGENTS} on {args.instance} through a planner daemon on loopback ({args.db})",
          flush=True)
    status = main(["evaluate", "--agents", DEMO_AGENTS, "--instances", args.instance, "--episodes",
                   str(args.episodes), "--lookahead", args.lookahead, "--db", str(args.db)])
    if status != 0:
        return status
    print("\n== replay --verify of run 1", flush=True)
    status = main(["replay", "--db", str(args.db), "--run", "1", "--episode", "0", "--verify"])
    if status != 0:
        return status
    print("\n== leaderboard", flush=True)
    return main(["leaderboard", "--db", str(args.db), "--out", str(args.out), "--runs"])
