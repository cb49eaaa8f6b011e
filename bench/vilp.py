"""Seconds per VI LP decision from mid-episode states, and the LP sizes.

For each instance and lookahead: one uniformly random trajectory (seed 0) gives the states; a fresh agent first
decides at step ``--start - 1`` (this warm-up decision builds the GLOP model and solves it cold; its time is printed
as ``first``), then decides on ``--decisions`` consecutive states, which are timed (median and p90 of wall seconds,
and the median of process CPU seconds, which is less sensitive to other load on the machine), so the warm start
across decisions counts as in an episode.

    python bench/vilp.py                                      # every domain, instances 1, 5, 10, lookahead 4 and 9
    python bench/vilp.py --instances sysadmin:1,5 --lookaheads 9 --decisions 3

``--episodes N``: instead, short episodes as ``ippc evaluate`` plays them (a fresh agent per episode, seeds 0 ..
N-1, the first ``--decisions`` steps of each), once without and once with ``share_models``, alternating in this
process (the shared arm's first episode builds the models); prints CPU seconds per episode and of its first decision
per arm, and checks that both arms chose the same actions with the same LP values (NaN where pruned):

    python bench/vilp.py --instances game_of_life:10 --lookaheads 9 --episodes 3 --decisions 3
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from planner.agents.vilp import VILPAgent
from planner.agents.vilp_cache import SHARED
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator

from common import instance_names, random_trajectory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", default="all:1,5,10", help="DOMAIN:i,j;DOMAIN:k or all:1,5,10")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--decisions", type=int, default=5)
    parser.add_argument("--start", type=int, default=10, help="first timed step of the episode")
    parser.add_argument("--episodes", type=int, default=0, help="paired short episodes, without and with sharing")
    args = parser.parse_args()
    if args.episodes:
        return paired_episodes(args)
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


def episode(mdp: FactoredMDP, seed: int, decisions: int, **options: object) -> tuple[float, float, list[Any]]:
    """A fresh agent's first ``decisions`` steps of episode ``seed``: (CPU s of the episode, of its first decision,
    [(action, LP values (N_a,)) per step])."""
    begin = time.process_time()
    agent = VILPAgent(mdp, seed=seed, **options)
    sim = Simulator(mdp, seed)
    state = sim.reset()
    first, played = 0.0, []
    for t in range(min(decisions, mdp.horizon)):
        action = agent.act(state, mdp.horizon - t)
        if t == 0:
            first = time.process_time() - begin
        played.append((action, agent.last_values.copy()))
        state, _ = sim.step(state, action, t)
    return time.process_time() - begin, first, played


def paired_episodes(args: argparse.Namespace) -> int:
    """CPU seconds per episode without / with ``share_models``; 1 if the arms' actions or values differ."""
    print(f"{'instance':32s} {'K':>2s} {'ep':>2s} {'cpu off':>8s} {'cpu on':>8s} {'first off':>9s} "
          f"{'first on':>8s} same")
    differ = False
    for name in instance_names(args.instances):
        mdp = catalog.load(name)
        for lookahead in (int(k) for k in args.lookaheads.split(",")):
            SHARED.clear()
            totals: dict[bool, list[float]] = {False: [], True: []}
            for seed in range(args.episodes):
                runs = {share: episode(mdp, seed, args.decisions, lookahead=lookahead, share_models=share)
                        for share in (False, True)}
                same = all(a == b and np.array_equal(u, v, equal_nan=True)
                           for (a, u), (b, v) in zip(runs[False][2], runs[True][2], strict=True))
                differ |= not same
                for share in (False, True):
                    totals[share].append(runs[share][0])
                print(f"{name:32s} {lookahead:2d} {seed:2d} {runs[False][0]:8.2f} {runs[True][0]:8.2f} "
                      f"{runs[False][1]:9.2f} {runs[True][1]:8.2f} {same}", flush=True)
            print(f"{name:32s} {lookahead:2d} mean {statistics.mean(totals[False]):8.2f} "
                  f"{statistics.mean(totals[True]):8.2f}  (CPU s per episode of {args.decisions} decisions)",
                  flush=True)
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
