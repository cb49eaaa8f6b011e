"""Our agent inside pyRDDLGym's own simulator (``pyRDDLGym.make`` + ``client.pyrddlgym.PlannerAgent``) against the
same agent in our simulator (what ``ippc simulate`` runs): mean ± SE of each and their difference in standard errors.
The two simulators draw different random numbers, so the episodes are independent samples, not paired.

    OPENBLAS_NUM_THREADS=1 nice -n 15 .venv/bin/python bench/pyrddlgym_agent.py sysadmin_inst_mdp__1 \
        --agent vbp --option lookahead=4 --episodes 30

Prints one line per episode (resume by reading them; nothing is stored).
"""

from __future__ import annotations

import argparse
import math
import time

from client.stats import mean_se


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("instance", help="a shipped instance or rddlrepository name")
    parser.add_argument("--agent", default="vbp")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", choices=("pyrddlgym", "ours"), help="run one side only")
    args = parser.parse_args()

    import pyRDDLGym

    from client.pyrddlgym import PlannerAgent
    from planner.agents import build_agent
    from planner.rddl import catalog
    from planner.simulator import run_episode

    options = dict(item.split("=", 1) for item in args.option)
    files = catalog.find(args.instance)
    results: dict[str, list[float]] = {}
    if args.only != "ours":
        env = pyRDDLGym.make(str(files.domain_path), str(files.instance_path))
        agent = PlannerAgent(files.domain_path, files.instance_path, agent=args.agent, seed=args.seed, **options)
        returns = results["pyrddlgym"] = []
        for e in range(args.episodes):
            start = time.process_time()
            stats = agent.evaluate(env, episodes=1, seed=args.seed + e)
            returns.append(float(stats["mean"]))
            print(f"pyrddlgym episode {e:3d}: return {returns[-1]:9.3f}  ({time.process_time() - start:.1f} CPU s)",
                  flush=True)
    if args.only != "pyrddlgym":
        mdp = catalog.load(args.instance)
        ours = build_agent(args.agent, mdp, **options)
        returns = results["ours"] = []
        for e in range(args.episodes):
            start = time.process_time()
            returns.append(run_episode(mdp, ours, args.seed + e).total)
            print(f"ours      episode {e:3d}: return {returns[-1]:9.3f}  ({time.process_time() - start:.1f} CPU s)",
                  flush=True)
    summary = {side: mean_se(values) for side, values in results.items()}
    for side, (mean, se) in summary.items():
        print(f"{args.instance} {args.agent} {options} in {side:9s}: {mean:.3f} ± {se:.3f} over {args.episodes} "
              "episodes")
    if len(summary) == 2:
        (m1, s1), (m2, s2) = summary["pyrddlgym"], summary["ours"]
        gap = (m1 - m2) / math.hypot(s1, s2) if s1 or s2 else 0.0
        print(f"difference pyrddlgym - ours: {m1 - m2:+.3f} ({gap:+.2f} SE of the difference)")


if __name__ == "__main__":
    main()
