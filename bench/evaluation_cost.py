"""Projected CPU-hours of an evaluation (``ippc evaluate``'s agents, instances, lookaheads and episodes), from a few
timed decisions per (agent, lookahead, instance) on the agent's own episode.

What one episode costs, as ``ippc evaluate --local`` plays it (a fresh agent per episode, ``horizon`` decisions H):

* ``build``: constructing the agent;
* ``first``: its first decision (step 0: models built lazily and solved cold, e.g. the VI LP's GLOP model);
* ``steady``: the median of decisions 1 .. ``--decisions - 1`` of the same episode (warm starts kept), charged to
  every step with the full lookahead K after the first (steps 1 .. H - K);
* ``tail``: the last K - 1 decisions plan for the steps left only (K - 1 down to 1), each lookahead once and often on a
  model built for it: measured with the same agent, on the state its timed decisions reached, at K - 1, (K + 1) // 2,
  2 and 1 steps left (in that order), and interpolated linearly in the steps left in between.

Projected CPU seconds of a run on an instance = episodes x (build + first + (H - K) x steady + tail). The machine is
shared, so every figure is process CPU time (``time.process_time``), not wall time. The sample is the episode of the
evaluation's own seed for episode 0 (base seed ``--seed``), so the timed states are those the evaluation will reach.

``--sample 1,5,10`` times only those instance numbers of each domain and projects the others: each run's CPU
seconds per episode, interpolated in the instance's size (state variables x legal joint actions) between the timed
instances of its domain, proportionally beyond the largest (``common.interpolate_by_size``); those rows are marked
``~``. An estimate, as good as the size model and the timed episodes: at 9ffef7c, on one projected instance per
domain timed directly (game_of_life_7, elevators_8, recon_8, skill_teaching_7, crossing_traffic_7, navigation_7,
sysadmin_3, traffic_3), the projection of all runs together was 1.05x the timed cost (0.83x-1.45x per instance; one run
on one instance 0.46x-4x, the widest where one timed episode's states set the cost, crossing_traffic and navigation).

Resumable: every measurement is appended to ``--out`` (JSON lines, with the code version) and reused when rerun with
the same ``--decisions``; ``--fresh`` ignores the cache file (e.g. after a speed change, with another ``--out``).

    python bench/evaluation_cost.py                                       # the full protocol: 80 instances
    python bench/evaluation_cost.py --sample 1,5,10                       # time 24 instances, project the other 56
    python bench/evaluation_cost.py --agents vilp --instances sysadmin:10 --lookaheads 9 --decisions 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the ippc command line does; before numpy is imported

import numpy as np  # noqa: E402

from client.results.runs import RunSpec, code_version, episode_seed, parse_agent_options, run_specs  # noqa: E402
from planner.agents import REGISTRY, AgentError, build_agent  # noqa: E402
from planner.mdp import FactoredMDP  # noqa: E402
from planner.rddl import catalog  # noqa: E402

from common import instance_names, instance_size, interpolate_by_size, time_decisions  # noqa: E402

PROTOCOL_AGENTS = "vbp,vilp,arollout,sogbofa,mfvi,csvi,noop,random"


def measure(mdp: FactoredMDP, spec: RunSpec, seed: int, decisions: int) -> dict[str, Any]:
    """Time one episode's worth of samples of ``spec`` on ``mdp``: build, the first ``decisions`` steps of the
    agent's own episode (simulator and agent seeded with ``seed``) and the tail lookaheads K-1 .. 1."""
    begin = time.process_time()
    agent = build_agent(spec.key.agent, mdp, **spec.options)
    build = time.process_time() - begin
    agent.reset(seed)
    timed = time_decisions(mdp, agent, 0, decisions, None, seed)
    lookahead = min(spec.key.lookahead, mdp.horizon)
    tail = {}
    for steps_left in sorted({k for k in (lookahead - 1, (lookahead + 1) // 2, 2, 1) if 1 <= k < lookahead},
                             reverse=True):
        begin = time.process_time()
        agent.act(timed.next_state, steps_left)
        tail[str(steps_left)] = time.process_time() - begin
    return {"build": build, "decisions": timed.cpu, "tail": tail}


def tail_cpu(tail: dict[str, float], lookahead: int) -> float:
    """CPU seconds of the decisions with 1 .. K-1 steps left, interpolated from the measured ones."""
    if not tail:
        return 0.0
    known = sorted((int(k), v) for k, v in tail.items())
    return float(np.sum(np.interp(np.arange(1, lookahead), [k for k, _ in known], [v for _, v in known])))


def episode_cpu(rec: dict[str, Any], horizon: int, lookahead: int) -> float:
    """Projected CPU seconds of one episode from a measurement (see the module docstring)."""
    first, rest = rec["decisions"][0], rec["decisions"][1:]
    steady = statistics.median(rest) if rest else first
    full_steps = horizon - max(lookahead, 1) + 1        # steps 0 .. H - K plan with the full lookahead
    return rec["build"] + first + (full_steps - 1) * steady + tail_cpu(rec["tail"], min(lookahead, horizon))


def load_cache(path: Path) -> dict[tuple[str, str, int, str, int], dict[str, Any]]:
    cache = {}
    if path.exists():
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            if isinstance(rec.get("tail"), list):     # every tail lookahead measured, K-1 down to 1
                rec["tail"] = {str(len(rec["tail"]) - i): v for i, v in enumerate(rec["tail"])}
            cache[(rec["agent"], rec["options"], rec["lookahead"], rec["instance"], rec["n_decisions"])] = rec
    return cache


def hours(seconds: float) -> str:
    return f"{seconds / 3600:8.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", default=PROTOCOL_AGENTS, help="comma separated; unregistered ones are listed")
    parser.add_argument("--instances", default="ippc2011", help="an ippc evaluate instance spec")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's base seed (its episode 0 is timed)")
    parser.add_argument("--option", action="append", default=[], metavar="AGENT.KEY=VALUE")
    parser.add_argument("--decisions", type=int, default=3, help="decisions timed from step 0 (>= 2: first + steady)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/evaluation_cost.jsonl"))
    parser.add_argument("--fresh", action="store_true", help="ignore measurements already in --out")
    parser.add_argument("--sample", default="", metavar="I,J,...",
                        help="time only these instance numbers of each domain, project the others by size")
    parser.add_argument("--top", type=int, default=12, help="list the most expensive (agent, K, instance) runs")
    args = parser.parse_args()

    requested = [a for a in args.agents.split(",") if a]
    missing = [a for a in requested if a not in REGISTRY]
    agents = [a for a in requested if a in REGISTRY]
    specs = run_specs(agents, [int(k) for k in args.lookaheads.split(",")], parse_agent_options(args.option, agents))
    names = instance_names(args.instances)
    sample = {int(i) for i in args.sample.split(",") if i.strip()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cache = {} if args.fresh else load_cache(args.out)
    version = code_version()
    per_run: dict[tuple[str, int], float] = defaultdict(float)
    rows: list[tuple[float, str, int, str, float]] = []
    sampled = 0.0
    skipped: list[str] = []
    untimed: list[tuple[str, str, int]] = []                      # (instance, domain, size) projected by size
    timed: dict[tuple[str, Any], list[tuple[float, float, float]]] = defaultdict(list)  # (size, episode s, steady)
    for name in names:
        mdp = catalog.load(name)
        index = catalog.competition_index(name)
        if sample and index is not None and index not in sample:
            untimed.append((name, mdp.domain, instance_size(mdp)))
            continue
        seed = episode_seed(args.seed, name, 0)
        for spec in specs:
            key = (spec.key.agent, spec.key.options, spec.key.lookahead, name, args.decisions)
            rec = cache.get(key)
            if rec is None:
                rec = {"agent": spec.key.agent, "options": spec.key.options, "lookahead": spec.key.lookahead,
                       "instance": name, "n_decisions": args.decisions, "code_version": version}
                try:
                    rec.update(measure(mdp, spec, seed, args.decisions))
                except AgentError as exc:
                    rec["skipped"] = str(exc)
                with args.out.open("a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                cache[key] = rec
            label = f"{spec.key.label}@{spec.key.lookahead}" if spec.key.lookahead else spec.key.label
            if "skipped" in rec:
                skipped.append(f"{label} on {name}: {rec['skipped']}")
                continue
            sampled += rec["build"] + sum(rec["decisions"]) + sum(rec["tail"].values())
            total = args.episodes * episode_cpu(rec, mdp.horizon, spec.key.lookahead)
            steady = statistics.median(rec["decisions"][1:] or rec["decisions"])
            timed[(mdp.domain, spec.key)].append((instance_size(mdp), total, steady))
            per_run[(spec.key.label, spec.key.lookahead)] += total
            rows.append((total, label, spec.key.lookahead, name, steady))
            print(f"{label:14} {name:32} steady {steady:8.3f} s/decision  projected {hours(total)} CPU-h", flush=True)
    for name, domain, size in untimed:
        for spec in specs:
            label = f"{spec.key.label}@{spec.key.lookahead}" if spec.key.lookahead else spec.key.label
            points = timed.get((domain, spec.key))
            if not points:
                skipped.append(f"{label} on {name}: no timed instance of its domain to project from")
                continue
            total = interpolate_by_size([(s, t) for s, t, _ in points], size)
            steady = interpolate_by_size([(s, d) for s, _, d in points], size)
            per_run[(spec.key.label, spec.key.lookahead)] += total
            rows.append((total, label, spec.key.lookahead, f"~{name}", steady))
            print(f"{label:14} ~{name:31} steady {steady:8.3f} s/decision  projected {hours(total)} CPU-h")

    print(f"\nprojected CPU-hours: {len(names)} instances x {args.episodes} episodes (code {version}; "
          f"timed: {args.decisions} decisions from step 0 + the tail, episode 0 of base seed {args.seed}"
          + (f"; {len(untimed)} instances not timed but projected by size from instances {args.sample}"
             if untimed else "") + ")")
    print(f"{'agent':24} {'lookahead':>9} {'CPU-h':>8}")
    per_agent: dict[str, float] = defaultdict(float)
    for (label, k), total in sorted(per_run.items()):
        per_agent[label] += total
        print(f"{label:24} {k or '-':>9} {hours(total)}")
    print(f"{'':24} {'':>9} {'--------':>8}")
    for label, total in sorted(per_agent.items()):
        print(f"{label:24} {'all':>9} {hours(total)}")
    print(f"{'total':24} {'':>9} {hours(sum(per_agent.values()))}")
    print("\nthe most expensive runs (CPU-h, steady CPU s per decision):")
    for total, label, _, name, steady in sorted(rows, reverse=True)[:args.top]:
        print(f"  {label:14} {name:32} {hours(total)} {steady:8.3f}")
    print(f"\nCPU seconds of the samples behind this projection: {sampled:.0f} (cached ones included)")
    for line in skipped:
        print(f"skipped: {line}")
    if missing:
        print(f"not registered, not projected: {', '.join(missing)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
