"""THTS throughput: trials and new decision nodes per CPU second, and the share of time spent initializing nodes
(the determinization heuristic, action representatives, reward locks) versus walking and backing up the tree.

For every instance, one decision per state of a uniformly random trajectory (``common.random_trajectory``), each
from a fresh episode (no graph reuse), with a fixed CPU budget per decision. Printed per instance: medians over the
states of trials/s, new nodes/s, CPU microseconds per trial and per new node, the initialization share (wall clock
inside node creation over the decision's wall time), and the heuristic depth. Run under ``nice``; the machine may be
shared, so compare ratios measured in one run.

    python bench/thts.py --instances all:1 --seconds 0.5 --states 5
    python bench/thts.py --instances sysadmin:1,10 --option heuristic=rollout
    python bench/thts.py --instances sysadmin:10 game_of_life:10 --seconds 0.9 --option heuristic=auto \
        --option rollout_depth=9 --option common_draws=true
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: BLAS threads only contend on a shared machine

import argparse
import time

import numpy as np

from planner.agents import build_agent
from planner.rddl import catalog

from common import instance_names, random_trajectory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", nargs="+", default=["all:1"])
    parser.add_argument("--seconds", type=float, default=0.5, help="CPU seconds per decision")
    parser.add_argument("--states", type=int, default=5, help="states of the random trajectory (first ones)")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="THTS option")
    args = parser.parse_args()
    options = dict(item.split("=", 1) for item in args.option)
    print(f"{'instance':32} {'trials/s':>9} {'nodes/s':>9} {'us/trial':>9} {'us/node':>8} {'init':>5} "
          f"{'depth':>5}")
    for spec in args.instances:
        for name in instance_names(spec):
            mdp = catalog.load(name)
            agent = build_agent("thts", mdp, **{"seconds": args.seconds, **options})
            rows = []
            for t, state in enumerate(random_trajectory(mdp, args.states)):
                agent.reset(t)
                wall, cpu = time.perf_counter(), time.process_time()
                agent.act(state, mdp.horizon - t)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                d = agent.last
                if d.iterations == 0:                    # solved at once: nothing to measure
                    continue
                rows.append((d.iterations / cpu, d.extra["new_nodes"] / cpu,
                             1e6 * cpu / d.iterations,
                             1e6 * cpu / max(1, d.extra["new_nodes"]), d.extra["init_seconds"] / wall))
            if not rows:
                print(f"{name:32} every decision solved at once", flush=True)
                continue
            med = np.median(np.array(rows), axis=0)
            print(f"{name:32} {med[0]:9.0f} {med[1]:9.0f} {med[2]:9.0f} {med[3]:8.0f} {med[4]:5.0%} "
                  f"{agent.depth:5d}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
