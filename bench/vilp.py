"""Seconds per VI LP decision from mid-episode states, and the LP sizes.

For each instance and lookahead: one uniformly random trajectory (seed 0) gives the states; a fresh agent first
decides at step ``--start - 1`` (this warm-up decision builds the GLOP model and solves it cold; its time is printed
as ``first``), then decides on ``--decisions`` consecutive states, which are timed (median and p90 of wall seconds,
and the median of process CPU seconds, which is less sensitive to other load on the machine), so the warm start
across decisions counts as in an episode.

    python bench/vilp.py                                      # every domain, instances 1, 5, 10, lookahead 4 and 9
    python bench/vilp.py --instances sysadmin:1,5 --lookaheads 9 --decisions 3
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from planner.agents.vilp import VILPAgent
from planner.rddl import catalog

from common import instance_names, random_trajectory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", default="all:1,5,10", help="DOMAIN:i,j;DOMAIN:k or all:1,5,10")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--decisions", type=int, default=5)
    parser.add_argument("--start", type=int, default=10, help="first timed step of the episode")
    args = parser.parse_args()
    print(f"{'instance':32s} {'K':>2s} {'columns':>8s} {'rows':>7s} {'first':>7s} {'median':>7s} {'p90':>7s} "
          f"{'cpu':>7s} {'solves':>6s} {'iters':>7s}")
    for name in instance_names(args.instances):
        mdp = catalog.load(name)
        states = random_trajectory(mdp, args.start + args.decisions)
        for lookahead in (int(k) for k in args.lookaheads.split(",")):
            agent = VILPAgent(mdp, lookahead=lookahead)
            start = time.perf_counter()
            agent.act(states[args.start - 1], mdp.horizon - args.start + 1)
            first = time.perf_counter() - start
            times, cpu, solves, iters = [], [], [], []
            for t in range(args.start, args.start + args.decisions):
                start, start_cpu = time.perf_counter(), time.process_time()
                agent.act(states[t], mdp.horizon - t)
                times.append(time.perf_counter() - start)
                cpu.append(time.process_time() - start_cpu)
                solves.append(agent.last.extra["solves"])
                iters.append(agent.last.iterations)
            extra = agent.last.extra
            print(f"{name:32s} {lookahead:2d} {extra.get('lp_columns', 0):8d} {extra.get('lp_rows', 0):7d} "
                  f"{first:7.3f} {statistics.median(times):7.3f} {float(np.percentile(times, 90)):7.3f} "
                  f"{statistics.median(cpu):7.3f} "
                  f"{statistics.median(solves):6.0f} {statistics.median(iters):7.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
