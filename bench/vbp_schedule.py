"""The quality/time frontier of VBP's schedule: episode returns under common random numbers, paired differences.

Every configuration plays the same episodes (``ippc evaluate``'s seed rule, so episode e here is episode e of an
evaluation) on every instance; per instance it prints the mean return ± standard error, the paired difference
against ``--baseline`` ± its standard error (the same seeds, so the difference cancels most of the simulator's noise),
the median process CPU seconds per decision, the mean number of iterations and the fraction of decisions that
converged. The summary scores each configuration on each instance IPPC-style, ``(mean - floor) / (best - floor)``
with the shipped IPPC 2011 floors and the best mean of the compared configurations, averages over the instances and
marks the frontier: the configurations that no other one beats on both the average score and the CPU time.

A configuration is ``NAME:key=value,...`` (``NAME:`` alone is vbp's defaults; ``agent=arollout`` plays another agent
with the same episodes, as a yardstick). Results are cached per (agent, options, lookahead, instance, episode) in
``--cache`` (JSON lines), so reruns resume and new configurations reuse nothing but add their own episodes.

    python bench/vbp_schedule.py --instances game_of_life:1,5,10 sysadmin:1,5,10 --episodes 10 \\
        --config v1:iterations=40,anneal=30 --config long:iterations=200,anneal=150 --config arollout:agent=arollout
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: BLAS threads only contend on a shared machine

import argparse
import json
import signal
import statistics
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from client.results.runs import episode_seed
from client.results.tables import ippc2011_floors
from planner.agents import agent_class, build_agent
from planner.agents.base import resolve_options
from planner.rddl import catalog
from planner.simulator import Simulator

from common import instance_names


@dataclass(frozen=True)
class Config:
    """A named agent configuration: ``options`` as given (strings); ``config`` its fully resolved options (every
    option's value, so a change of the agent's defaults never reuses episodes of the old ones)."""

    name: str
    agent: str
    options: dict[str, str]

    @property
    def config(self) -> dict[str, Any]:
        config = resolve_options(agent_class(self.agent), self.options)
        config.pop("lookahead", None)
        return config

    @property
    def key(self) -> str:
        return f"{self.agent}{json.dumps(self.config, sort_keys=True, separators=(',', ':'))}"

    def plays(self, key: str) -> bool:
        """Whether a cached record's ``key`` is this configuration: the same agent and the same value of every
        option both name (an option added since takes its default, which reproduces the old behaviour)."""
        agent, brace, text = key.partition("{")
        if agent != self.agent:
            return False
        cached, config = json.loads(brace + text), self.config
        return all(cached[k] == config[k] for k in cached.keys() & config.keys())


def parse_config(text: str) -> Config:
    """``NAME:key=value,...`` -> Config (``agent=`` picks the agent, vbp by default)."""
    name, sep, rest = text.partition(":")
    if not sep or not name:
        raise SystemExit(f"--config {text!r}: expected NAME:key=value,... (NAME: for the defaults)")
    options = {}
    for pair in filter(None, rest.split(",")):
        key, eq, value = pair.partition("=")
        if not eq:
            raise SystemExit(f"--config {text!r}: {pair!r} is not key=value")
        options[key.strip()] = value.strip()
    agent = options.pop("agent", "vbp")
    resolve_options(agent_class(agent), options)              # unknown options fail here, before any episode
    return Config(name, agent, options)


def play(job: tuple[str, dict[str, str], int, str, int, int]) -> dict[str, Any]:
    """One episode (agent, options, lookahead, instance, index, seed) -> its cache record."""
    agent_name, options, lookahead, instance, index, seed = job
    mdp = catalog.load(instance)
    agent = build_agent(agent_name, mdp, lookahead=lookahead, **options)
    sim = Simulator(mdp, seed)
    state = sim.reset()
    agent.reset(seed)
    total, cpu, iterations, converged = 0.0, [], [], []
    for t in range(mdp.horizon):
        start = time.process_time()
        action = agent.act(state, mdp.horizon - t)
        cpu.append(time.process_time() - start)
        iterations.append(agent.last.iterations)
        converged.append(agent.last.converged)
        state, reward = sim.step(state, action, t)
        total += reward
    return {"return": total, "cpu": cpu, "iterations": iterations, "converged": converged}


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def mean_se(values: list[float]) -> tuple[float, float]:
    if not values:
        return float("nan"), float("nan")
    if len(values) == 1:
        return values[0], float("nan")
    return statistics.fmean(values), statistics.stdev(values) / len(values) ** 0.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", nargs="+", default=["game_of_life:1,5,10", "sysadmin:1,5,10"])
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="base seed of ippc evaluate's seed rule")
    parser.add_argument("--config", action="append", default=[], help="NAME:key=value,... (repeatable)")
    parser.add_argument("--baseline", default=None, help="the configuration differences are taken against "
                        "(default: the first)")
    parser.add_argument("--cache", type=Path, default=Path("results/vbp_schedule.jsonl"))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--report", action="store_true", help="only report what the cache holds, play nothing")
    parser.add_argument("--frontier-out", type=Path, default=None, help="also write the summary as JSON: every "
                        "configuration's options, resolved options, score, CPU, whether it is on the frontier and its "
                        "per-instance means and paired differences")
    args = parser.parse_args()
    configs = [parse_config(c) for c in args.config] or [parse_config("defaults:")]
    baseline = args.baseline or configs[0].name
    if baseline not in {c.name for c in configs}:
        raise SystemExit(f"--baseline {baseline!r} is not a configuration")
    instances = instance_names(";".join(args.instances))

    cache: dict[tuple[str, int, str, int], dict[str, Any]] = {}
    if args.cache.exists():
        for line in args.cache.read_text().splitlines():
            rec = json.loads(line)
            for cfg in configs:
                if cfg.plays(rec["config"]):
                    cache[cfg.key, rec["lookahead"], rec["instance"], rec["episode"]] = rec
    todo = []
    for cfg in configs:
        for inst in instances:
            for e in range(args.episodes):
                if (cfg.key, args.lookahead, inst, e) not in cache:
                    todo.append((cfg, inst, e, episode_seed(args.seed, inst, e)))
    if todo and not args.report:
        print(f"{len(todo)} episodes to play ({len(cache)} cached)", flush=True)
        args.cache.parent.mkdir(parents=True, exist_ok=True)
        jobs = [(cfg.agent, cfg.options, args.lookahead, inst, e, seed) for cfg, inst, e, seed in todo]
        signal.signal(signal.SIGTERM, _interrupt)              # leaving the pool's block terminates its workers
        with get_context("spawn").Pool(args.workers) as pool, args.cache.open("a") as out:
            for (cfg, inst, e, seed), rec in zip(todo, pool.imap(play, jobs), strict=True):
                rec = {"config": cfg.key, "lookahead": args.lookahead, "instance": inst, "episode": e,
                       "seed": seed, **rec}
                cache[cfg.key, args.lookahead, inst, e] = rec
                out.write(json.dumps(rec) + "\n")
                out.flush()
                print(f"  {cfg.name:>14} {inst} episode {e}: {rec['return']:.2f} "
                      f"({statistics.median(rec['cpu']):.2f} s/decision)", flush=True)
    summary = report(configs, baseline, instances, args.episodes, args.lookahead, cache)
    if args.frontier_out is not None:
        run = {"instances": instances, "episodes": args.episodes, "lookahead": args.lookahead, "seed": args.seed,
               "baseline": baseline, "configs": summary}
        args.frontier_out.write_text(json.dumps(run, indent=1, sort_keys=True) + "\n")


def report(configs: list[Config], baseline: str, instances: list[str], episodes: int, lookahead: int,
           cache: dict[tuple[str, int, str, int], dict[str, Any]]) -> list[dict[str, Any]]:
    """Print the per-instance tables and the summary; returns the summary rows (name, agent, options, config,
    score, cpu, frontier, and per instance mean, se, diff, diff_se) of the configurations scored everywhere."""
    floors = ippc2011_floors()
    base = next(c for c in configs if c.name == baseline)
    scores: dict[str, list[float]] = {c.name: [] for c in configs}
    rows_by: dict[str, dict[str, dict[str, float]]] = {c.name: {} for c in configs}
    cpu_all: dict[str, list[float]] = {c.name: [] for c in configs}
    width = max(len(c.name) for c in configs)
    for inst in instances:
        print(f"\n{inst}, lookahead {lookahead}, {episodes} episodes; differences against {baseline}")
        print(f"  {'config':>{width}}  {'mean ± SE':>16}  {'paired diff ± SE':>18}  {'CPU s/dec':>9}  "
              f"{'iters':>6}  {'conv':>5}")
        recs = {c.name: [cache.get((c.key, lookahead, inst, e)) for e in range(episodes)] for c in configs}
        means = {}
        for cfg in configs:
            rows = [r for r in recs[cfg.name] if r is not None]
            if not rows:
                continue
            m, se = mean_se([r["return"] for r in rows])
            means[cfg.name] = m
            pairs = [r["return"] - b["return"] for r, b in zip(recs[cfg.name], recs[base.name], strict=True)
                     if r is not None and b is not None]
            dm, dse = mean_se(pairs)
            rows_by[cfg.name][inst] = {"mean": m, "se": se, "diff": dm, "diff_se": dse, "episodes": len(rows)}
            cpu = [c for r in rows for c in r["cpu"]]
            cpu_all[cfg.name] += cpu
            conv = [bool(c) for r in rows for c in r["converged"] if c is not None]
            iters = statistics.fmean(i for r in rows for i in r["iterations"])
            print(f"  {cfg.name:>{width}}  {m:8.2f} ± {se:5.2f}  {dm:+9.2f} ± {dse:6.2f}  "
                  f"{statistics.median(cpu):9.3f}  {iters:6.0f}  {np.mean(conv) if conv else float('nan'):5.2f}")
        files = catalog.find(inst)
        floor = floors.get((files.domain, files.index))
        if floor is None or not means:
            continue
        best = max(means.values())
        for name, m in means.items():
            scores[name].append(max(0.0, m - floor) / (best - floor) if best > floor else 1.0)
    print(f"\nsummary over {len(instances)} instances: IPPC-style score against the best compared mean; the "
          "frontier (*) is not beaten on both score and CPU time")
    summary = {c.name: (statistics.fmean(scores[c.name]), statistics.median(cpu_all[c.name]))
               for c in configs if scores[c.name] and len(scores[c.name]) == len(instances)}
    out = []
    by_name = {c.name: c for c in configs}
    for name, (score, cpu) in sorted(summary.items(), key=lambda kv: kv[1][1]):
        dominated = any(s >= score and c <= cpu and (s, c) != (score, cpu) for s, c in summary.values())
        print(f"  {'' if dominated else '*'}{name:>{width}}  score {score:.3f}  CPU {cpu:.3f} s/decision")
        cfg = by_name[name]
        out.append({"name": name, "agent": cfg.agent, "options": cfg.options, "config": cfg.config, "score": score,
                    "cpu": cpu, "frontier": not dominated, "instances": rows_by[name]})
    return out


if __name__ == "__main__":
    main()
