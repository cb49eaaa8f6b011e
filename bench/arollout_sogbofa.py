"""Seconds per decision of ARollout and the SOGBOFA-style planner, and the exact optima of small instances.

Latency mode (default): for each instance, a uniformly random episode (seed 0) gives mid-episode states; each agent
decides on ``--decisions`` consecutive states from step ``--start`` (warm starts count, as in an episode). Prints
median and p90 wall seconds, the median process CPU seconds (steadier on a shared machine), and for SOGBOFA the median
number of gradient updates and the share of converged decisions.

    python bench/arollout_sogbofa.py                                   # instances 1, 5, 10 of every domain
    python bench/arollout_sogbofa.py --instances sysadmin:1,10 --agents sogbofa --lookaheads 9

Exact mode: the optimal expected return V*_H(s_0) over the full horizon for every instance the exact solver accepts.

    python bench/arollout_sogbofa.py --exact --instances all:1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from planner.agents import AgentError, build_agent
from planner.agents.exact import solver_for
from planner.rddl import catalog

from common import instance_names, random_trajectory


def latency(args: argparse.Namespace) -> None:
    print(f"{'agent':9} {'K':>2} {'instance':30} {'median s':>9} {'p90 s':>9} {'cpu s':>9} {'updates':>8} "
          f"{'conv':>5}")
    for name in instance_names(args.instances):
        mdp = catalog.load(name)
        states = random_trajectory(mdp, args.start + args.decisions)
        for agent_name in args.agents.split(","):
            for k in (int(x) for x in args.lookaheads.split(",")):
                agent = build_agent(agent_name, mdp, lookahead=k)
                agent.reset(0)
                seconds, cpu, updates, converged = [], [], [], []
                for t in range(args.start, args.start + args.decisions):
                    start, start_cpu = time.perf_counter(), time.process_time()
                    agent.act(states[t], mdp.horizon - t)
                    seconds.append(time.perf_counter() - start)
                    cpu.append(time.process_time() - start_cpu)
                    updates.append(agent.last.iterations)
                    converged.append(bool(agent.last.converged))
                print(f"{agent_name:9} {k:>2} {name:30} {statistics.median(seconds):9.4f} "
                      f"{float(np.percentile(seconds, 90)):9.4f} {statistics.median(cpu):9.4f} "
                      f"{statistics.median(updates):8.0f} {np.mean(converged):5.2f}", flush=True)


def exact(args: argparse.Namespace) -> None:
    for name in instance_names(args.instances):
        mdp = catalog.load(name)
        start = time.perf_counter()
        try:
            solver = solver_for(mdp, args.max_states)
        except AgentError as exc:
            print(f"{name:30} skipped: {exc}", flush=True)
            continue
        value = solver.value_table(mdp.horizon)[solver.space.index(mdp.init_state)]
        print(f"{name:30} states {solver.space.size:7d}  V*_{mdp.horizon}(s0) = {value:12.6f}  "
              f"({time.perf_counter() - start:.1f} s)", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", default="arollout,sogbofa")
    parser.add_argument("--instances", default="all:1,5,10", help="DOMAIN:i,j;DOMAIN:k or all:1,5,10")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--decisions", type=int, default=5, help="consecutive decisions timed per configuration")
    parser.add_argument("--start", type=int, default=10, help="first timed step of the episode")
    parser.add_argument("--exact", action="store_true", help="print exact optima instead of latencies")
    parser.add_argument("--max-states", type=int, default=2**16)
    args = parser.parse_args()
    exact(args) if args.exact else latency(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
