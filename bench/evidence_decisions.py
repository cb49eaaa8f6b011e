"""Do two versions of the evidence planners (mfvi, csvi) decide alike on a fixed set of states?

The states are ARollout's own episode (simulator seed 0, lookahead 4) on each instance, steps 0 .. ``--steps - 1``,
so they do not depend on the planners compared. Each agent decides on every state afresh (``reset(0)``, ``steps_left
= horizon - t``); per decision the action, the ELBO it reports and the probability of its action. Run ``decide`` once
per version (``PYTHONPATH`` pointing at a checkout of the other version), then ``compare``:

    PYTHONPATH=/tmp/old python bench/evidence_decisions.py decide --out old.jsonl
    python bench/evidence_decisions.py decide --out new.jsonl
    python bench/evidence_decisions.py compare old.jsonl new.jsonl

``compare`` prints the identical actions, the largest ELBO difference, and every differing decision with both
versions' action probabilities (a tie when the first version's probability of its action is within ``--tie`` of
the second's probability of the other one is not a change). Resumable: finished (agent, instance) pairs are skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from planner.agents import build_agent  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.simulator import Simulator  # noqa: E402

from common import instance_names  # noqa: E402


def states_of(name: str, steps: int) -> list[np.ndarray]:
    """States s_0 .. s_{steps-1} (n,) of ARollout's episode (lookahead 4, simulator seed 0)."""
    mdp = catalog.load(name)
    agent = build_agent("arollout", mdp, lookahead=4)
    agent.reset(0)
    sim = Simulator(mdp, 0)
    states = [sim.reset()]
    for t in range(min(steps, mdp.horizon) - 1):
        states.append(sim.step(states[-1], agent.act(states[-1], mdp.horizon - t), t)[0])
    return states


def decide(args: argparse.Namespace) -> None:
    done = set()
    if args.out.exists():
        done = {(r["agent"], r["instance"]) for r in map(json.loads, args.out.read_text().splitlines())}
    with args.out.open("a") as out:
        for name in instance_names(args.instances):
            mdp = catalog.load(name)
            states = states_of(name, args.steps)
            for agent_name in args.agents.split(","):
                if (agent_name, name) in done:
                    continue
                agent = build_agent(agent_name, mdp, lookahead=args.lookahead)
                rows = []
                for t, state in enumerate(states):
                    agent.reset(0)
                    action = agent.act(state, mdp.horizon - t)
                    rows.append({"t": t, "action": action, "value": agent.last.value,
                                 "q": float(agent.last.extra["q_first"])})
                out.write(json.dumps({"agent": agent_name, "instance": name, "decisions": rows}) + "\n")
                out.flush()
                print(agent_name, name, "done", flush=True)


def compare(args: argparse.Namespace) -> int:
    def load(path: Path) -> dict:
        return {(r["agent"], r["instance"]): r["decisions"] for r in map(json.loads, path.read_text().splitlines())}

    old, new = load(args.old), load(args.new)
    same = total = changes = 0
    worst = 0.0
    for key in sorted(set(old) & set(new)):
        for a, b in zip(old[key], new[key], strict=True):
            total += 1
            worst = max(worst, abs(a["value"] - b["value"]))
            if a["action"] == b["action"]:
                same += 1
            else:
                tie = abs(a["q"] - b["q"]) <= args.tie
                changes += int(not tie)
                print(f"{key[0]} {key[1]} t={a['t']}: {a['action']} (q {a['q']:.6f}) -> {b['action']} "
                      f"(q {b['q']:.6f}){' tie' if tie else ''}")
    print(f"{same}/{total} identical actions, {changes} changes that are not ties, largest ELBO difference "
          f"{worst:.3g}")
    return int(changes > 0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("decide")
    d.add_argument("--agents", default="mfvi,csvi")
    d.add_argument("--instances", default="all:1,10")
    d.add_argument("--lookahead", type=int, default=9)
    d.add_argument("--steps", type=int, default=6)
    d.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare")
    c.add_argument("old", type=Path)
    c.add_argument("new", type=Path)
    c.add_argument("--tie", type=float, default=1e-6)
    args = parser.parse_args()
    if args.command == "decide":
        decide(args)
        return 0
    return compare(args)


if __name__ == "__main__":
    sys.exit(main())
