"""Seconds per decision of every agent, from realistic mid-episode states.

States (``--states``): ``own`` (default) lets each agent play its own episode (simulator seed 0) and times its
decisions at steps ``--start`` .. ``--start + --decisions - 1``, the states it reaches itself; ``random`` times every
agent on the same uniformly random trajectory (seed 0), which in crossing_traffic and navigation has usually lost the
robot by step 10 and so measures the trivial case. Consecutive decisions keep warm starts, as in an episode, with
``steps_left = horizon - t``. Prints median and p90 wall seconds and the median process CPU seconds (less sensitive to
other load) per (agent, lookahead, instance), and the largest CPU seconds of one decision. An agent may be a preset
(``planner.agents.PRESETS``, e.g. ``competition``): it is timed as configured, with no lookahead of its own.

Resumable: every measurement is appended to ``--out`` (JSON lines) and skipped when rerun.

    python bench/decision_latency.py                       # all agents, lookahead 4 and 9, instances 1, 5, 10
    python bench/decision_latency.py --agents competition --instances sysadmin:10
    python bench/decision_latency.py --agents vbp --instances sysadmin:1,game_of_life:1 --lookaheads 9
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the ippc command line does; before numpy is imported

import numpy as np  # noqa: E402

from planner.agents import PRESETS, REGISTRY, AgentError, build_agent  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.rddl.errors import RDDLError  # noqa: E402

from common import instance_names, random_trajectory, time_decisions  # noqa: E402

NO_LOOKAHEAD = {"noop", "random", "exact"}
DEFAULT_AGENTS = "vbp,vilp,sogbofa,arollout,random,noop"


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", default=DEFAULT_AGENTS)
    parser.add_argument("--instances", default="all:1,5,10", help="DOMAIN:i,j;DOMAIN:k or all:1,5,10")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--decisions", type=int, default=5, help="consecutive decisions timed per configuration")
    parser.add_argument("--start", type=int, default=10, help="first timed step of the episode")
    parser.add_argument("--states", choices=("own", "random"), default="own",
                        help="own: each agent's own episode; random: one random trajectory for every agent")
    parser.add_argument("--out", type=Path, default=Path("bench/results/decision_latency.jsonl"))
    parser.add_argument("--options", type=json.loads, default={},
                        help='agent options for every agent, as JSON (e.g. \'{"stop_bounds": true}\'); a run with '
                             'options is recorded and resumed under them')
    args = parser.parse_args()

    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if args.out.exists():
        for line in args.out.read_text().splitlines():
            rec = json.loads(line)
            done.add((rec["agent"], rec["lookahead"], rec["instance"], rec.get("states", "random"),
                      json.dumps(rec.get("options", {}), sort_keys=True)))
    agents = [a for a in args.agents.split(",") if a]
    missing = [a for a in agents if a not in REGISTRY and a not in PRESETS]
    if missing:
        print(f"skipping unregistered agents: {', '.join(missing)}", file=sys.stderr)
    agents = [a for a in agents if a in REGISTRY or a in PRESETS]
    lookaheads = [int(k) for k in args.lookaheads.split(",")]
    names = instance_names(args.instances)
    print(f"{'agent':9} {'K':>2} {'instance':32} {'median s':>9} {'p90 s':>9} {'cpu s':>9} {'cpu max':>9}")
    for name in names:
        try:
            mdp = catalog.load(name)
        except RDDLError as exc:                        # an instance beyond the compiler's limits, named
            print(f"{'-':9} {'-':>2} {name:32} skipped: {exc}")
            continue
        states = random_trajectory(mdp, args.start + args.decisions) if args.states == "random" else None
        for agent_name in agents:
            for k in ([None] if agent_name in NO_LOOKAHEAD or agent_name in PRESETS else lookaheads):
                key = (agent_name, k, name, args.states, json.dumps(args.options, sort_keys=True))
                if key in done:
                    continue
                options = dict(args.options) if k is None else {**args.options, "lookahead": k}
                try:
                    agent = build_agent(agent_name, mdp, **options)
                except AgentError as exc:
                    print(f"{agent_name:9} {k or '-':>2} {name:32} skipped: {exc}")
                    continue
                agent.reset(0)
                timed = time_decisions(mdp, agent, args.start, args.decisions, states)
                seconds, cpu = timed.wall, timed.cpu
                rec = {"agent": agent_name, "lookahead": k, "instance": name, "states": args.states,
                       **({"options": args.options} if args.options else {}),
                       "seconds": seconds, "median": statistics.median(seconds), "p90": percentile(seconds, 90),
                       "cpu_median": statistics.median(cpu), "cpu": cpu, "cpu_max": max(cpu)}
                with args.out.open("a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                print(f"{agent_name:9} {k or '-':>2} {name:32} {rec['median']:9.4f} {rec['p90']:9.4f} "
                      f"{rec['cpu_median']:9.4f} {rec['cpu_max']:9.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
