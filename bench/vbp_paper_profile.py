"""Where the sweep schedule (``preset=paper``) spends a decision: outer iterations, inner updates per slice solve,
CPU seconds per slice solve, and optionally a cProfile of the whole run.

Plays the first ``--decisions`` decisions of episode 0 of ``ippc evaluate``'s seeds (the evaluation's own states)
with a fresh agent per instance, and per decision prints the outer iterations, the slice solves, the distribution of
their update counts (min, median, 90th percentile, max, and the share that hit the cap), CPU seconds per decision
and per slice solve.

    OPENBLAS_NUM_THREADS=1 python bench/vbp_paper_profile.py --instances game_of_life:5,sysadmin:5 --decisions 3
    OPENBLAS_NUM_THREADS=1 python bench/vbp_paper_profile.py --instances game_of_life:5 --decisions 1 --cprofile 25

``--compare``: instead, on each of the first ``--decisions`` states of the episode, one decision with the kernel's
slice solve (``VBPAgent.fused_slices = False``) and one with the fused one (``planner.agents.vbp_sweep``), in turn in
this process (fresh agents, same seed): CPU seconds of each, their ratio, and whether action, value and outer
iterations agree.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from client.results.runs import episode_seed, parse_agent_options  # noqa: E402
from planner.agents import build_agent  # noqa: E402
from planner.agents.vbp import VBPAgent  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.simulator import Simulator  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import instance_names  # noqa: E402


def profile_instance(instance: str, lookahead: int, decisions: int, options: dict[str, object],
                     base_seed: int) -> None:
    """Print one line per decision of the agent's own episode 0 on ``instance``."""
    mdp = catalog.load(instance)
    agent = build_agent("vbp", mdp, lookahead=lookahead, preset="paper", **options)
    assert isinstance(agent, VBPAgent)
    seed = episode_seed(base_seed, instance, 0)
    agent.reset(seed)
    solves: list[tuple[int, float]] = []        # (updates, CPU seconds) of every slice solve
    solve = agent.slice_solve()

    def timed(*args: object, **kwargs: object) -> tuple[np.ndarray | None, int, float]:
        begin = time.process_time()
        out = solve(*args, **kwargs)  # type: ignore[arg-type]
        solves.append((out[1], time.process_time() - begin))
        return out

    agent.slice_solve = lambda: timed  # type: ignore[method-assign]
    sim = Simulator(mdp, seed)
    state = sim.reset()
    cap = int(agent.config["inner_iterations"])
    for t in range(decisions):
        solves.clear()
        begin = time.process_time()
        action = agent.act(state, mdp.horizon - t)
        cpu = time.process_time() - begin
        counts = np.array([n for n, _ in solves])
        secs = np.array([s for _, s in solves])
        extra = agent.last.extra
        print(f"{instance} t={t} cpu={cpu:.2f}s outer={agent.last.iterations} converged={agent.last.converged} "
              f"eps={float(extra['eps']):.3f} solves={counts.size} updates={int(counts.sum())} "
              f"per-solve min/med/p90/max={counts.min()}/{statistics.median(counts.tolist()):g}/"
              f"{np.percentile(counts, 90):g}/{counts.max()} capped={float(np.mean(counts >= cap)):.2f} "
              f"solve-cpu={secs.sum():.2f}s ({1e3 * secs.sum() / max(1, counts.sum()):.2f} ms/update)", flush=True)
        state, _ = sim.step(state, action, t)


def compare_instance(instance: str, lookahead: int, decisions: int, options: dict[str, object],
                     base_seed: int) -> list[float]:
    """Print per state the CPU seconds of the kernel's and the fused slice solve; returns the ratios."""
    mdp = catalog.load(instance)
    seed = episode_seed(base_seed, instance, 0)
    sim = Simulator(mdp, seed)
    state = sim.reset()
    ratios = []
    for t in range(decisions):
        played = {}
        for fused in (False, True):
            agent = build_agent("vbp", mdp, lookahead=lookahead, preset="paper", **options)
            assert isinstance(agent, VBPAgent)
            agent.fused_slices = fused
            agent.reset(seed)
            begin = time.process_time()
            action = agent.act(state, mdp.horizon - t)
            played[fused] = (time.process_time() - begin, action, agent.last.value, agent.last.iterations)
        (old, a0, v0, i0), (new, a1, v1, i1) = played[False], played[True]
        ratios.append(new / old)
        print(f"{instance} t={t} kernel={old:.2f}s fused={new:.2f}s ratio={new / old:.3f} action {a0}/{a1} "
              f"value diff {abs(v1 - v0):.2e} outer {i0}/{i1}", flush=True)
        state, _ = sim.step(state, a1, t)
    return ratios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", default="game_of_life:5,sysadmin:5")
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--decisions", type=int, default=3)
    parser.add_argument("--option", action="append", default=[], help="extra vbp option key=value")
    parser.add_argument("--seed", type=int, default=0, help="ippc evaluate's base seed")
    parser.add_argument("--compare", action="store_true", help="kernel against fused slice solve, paired")
    parser.add_argument("--cprofile", type=int, default=0, help="print this many lines of a cProfile (cumulative)")
    args = parser.parse_args(argv)
    options: dict[str, object] = dict(parse_agent_options([f"vbp.{o}" for o in args.option], ["vbp"])["vbp"])
    if args.compare:
        ratios = [r for instance in instance_names(args.instances)
                  for r in compare_instance(instance, args.lookahead, args.decisions, options, args.seed)]
        print(f"fused / kernel CPU: median {statistics.median(ratios):.3f} (min {min(ratios):.3f}, max "
              f"{max(ratios):.3f}, {len(ratios)} decisions)")
        return 0
    profiler = cProfile.Profile() if args.cprofile else None
    for instance in instance_names(args.instances):
        if profiler is not None:
            profiler.enable()
        profile_instance(instance, args.lookahead, args.decisions, options, args.seed)
        if profiler is not None:
            profiler.disable()
    if profiler is not None:
        pstats.Stats(profiler).sort_stats("tottime").print_stats(args.cprofile)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
