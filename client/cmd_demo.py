"""``ippc demo``: the main job on the shipped data (what ``make demo`` runs)."""

from __future__ import annotations

import argparse
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="compile sysadmin_inst_mdp__1 and compare agents on it")
    p.add_argument("--instance", default="sysadmin_inst_mdp__1", help="shipped instance (default sysadmin_inst_mdp__1)")
    p.add_argument("--episodes", type=int, default=5, help="episodes per agent (default 5)")
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from client.cmd_rddl import describe, mean_and_se
    from planner.agents import build_agent
    from planner.rddl import catalog
    from planner.simulator import run_episode

    start = time.perf_counter()
    mdp = catalog.load(args.instance)
    print(describe(mdp, time.perf_counter() - start))
    print()
    for name in ("noop", "random"):
        agent = build_agent(name, mdp)
        returns = [run_episode(mdp, agent, seed).total for seed in range(args.episodes)]
        mean, se = mean_and_se(returns)
        print(f"{name:8} {mean:8.2f} ± {se:5.2f}  ({args.episodes} episodes, seeds 0..{args.episodes - 1})")
    return 0
