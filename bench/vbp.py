"""VBP measurements: seconds per decision, iterations, and the chosen action's regret against exact backward induction.

For each instance, one random-agent trajectory (seed 0) gives ``--decisions`` consecutive mid-episode states from step
``--start``; VBP decides on each in order (so the warm start carries over, as in an episode). Per setting it prints the
median / p90 seconds per decision, the median process CPU seconds per decision (steadier than wall time on a shared
machine), the median iterations, the fraction of decisions that converged and, when the exact solver handles the
instance (``--regret``), the mean regret Q*(s, a*) - Q*(s, a_vbp) of the K-step expected-reward objective and the
fraction of optimal choices.

    python bench/vbp.py --instances sysadmin:1 game_of_life:1 --lookahead 9
    python bench/vbp.py --instances elevators:1 --regret --set damping=0.5,0.8 --set iterations=50,150
    python bench/vbp.py --instances all:1 --set warm_start=true,false
    python bench/vbp.py --instances crossing_traffic:10 --start 1 --decisions 5   # the robot is still on the grid
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: BLAS threads only contend on a shared machine

import argparse
import itertools
import statistics
import time

import numpy as np

from planner.agents.vbp import VBPAgent
from planner.rddl import catalog

from common import instance_names, random_trajectory


def settings(pairs: list[str]) -> list[dict[str, str]]:
    """``["damping=0.5,0.8", "iterations=50"]`` -> the Cartesian product of option values."""
    keys, values = [], []
    for pair in pairs:
        key, _, vals = pair.partition("=")
        keys.append(key)
        values.append(vals.split(","))
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*values)] or [{}]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", nargs="+", default=["all:1"])
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--start", type=int, default=5)
    parser.add_argument("--decisions", type=int, default=10)
    parser.add_argument("--set", action="append", default=[], help="option=value1,value2 (repeatable)")
    parser.add_argument("--regret", action="store_true", help="compare with the exact solver (small instances)")
    args = parser.parse_args()
    for name in instance_names(";".join(args.instances)):
        mdp = catalog.load(name)
        trajectory = random_trajectory(mdp, args.start + args.decisions)
        states = list(enumerate(trajectory))[args.start:]
        exact_q = None
        if args.regret:
            from planner.agents.exact import solver_for
            solver = solver_for(mdp)
            exact_q = [solver.q_values(s, min(args.lookahead, mdp.horizon - t)) for t, s in states]
        for opts in settings(args.set):
            agent = VBPAgent(mdp, lookahead=args.lookahead, **opts)
            agent.reset(0)
            seconds, cpu, iterations, converged, regret = [], [], [], [], []
            for k, (t, state) in enumerate(states):
                start, start_cpu = time.perf_counter(), time.process_time()
                action = agent.act(state, mdp.horizon - t)
                seconds.append(time.perf_counter() - start)
                cpu.append(time.process_time() - start_cpu)
                iterations.append(agent.last.iterations)
                converged.append(bool(agent.last.converged))
                if exact_q is not None:
                    regret.append(float(exact_q[k].max() - exact_q[k][action]))
            seconds.sort()
            p90 = seconds[min(len(seconds) - 1, int(0.9 * len(seconds)))]
            label = " ".join(f"{k}={v}" for k, v in opts.items())
            line = (f"{name:32s} {label:40s} median {statistics.median(seconds):.3f}s"
                    f" p90 {p90:.3f}s cpu {statistics.median(cpu):.3f}s its {statistics.median(iterations):5.0f}"
                    f" conv {np.mean(converged):.2f}")
            if regret:
                line += f" regret {np.mean(regret):.3f} optimal {np.mean(np.array(regret) < 1e-9):.2f}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
