"""Where a planner's loss comes from: the truncated lookahead or its approximate inference.

On every instance the exact solver accepts, the states come from ``--episodes`` episodes of the exact full-horizon
policy (simulator seeds 0, 1, ...), so they are the states a good player visits. At each state s with ``h`` steps
left and every lookahead K, three first actions are compared under the full-horizon values ``Q*_h(s, .)``:

* ``truncation``: exact backward induction over K steps (``argmax Q*_K``), the best any K-step planner can do;
* ``approximation``: each planner's choice, scored by its regret against ``argmax Q*_K`` under ``Q*_K`` itself
  (what the planner loses on its own objective);
* ``total``: the planner's regret under ``Q*_h`` (what the episode loses).

Printed per (instance, K, agent): mean regrets per decision and the share of decisions that pick an optimal action.
A planner whose approximation regret is ~0 but whose total regret is large is limited by the lookahead, not by its
inference.

    python bench/horizon_gap.py --instances crossing_traffic:1 navigation:1 --lookaheads 4,9
    python bench/horizon_gap.py --agents vbp,vilp --episodes 2
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: BLAS threads only contend on a shared machine

import argparse

import numpy as np

from planner.agents import AgentError, build_agent
from planner.agents.exact import solver_for
from planner.rddl import catalog
from planner.simulator import run_episode

from common import instance_names

REGRET_TOL = 1e-6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", nargs="+", default=["all:1"])
    parser.add_argument("--agents", default="vbp,vilp,sogbofa,arollout")
    parser.add_argument("--lookaheads", default="4,9")
    parser.add_argument("--episodes", type=int, default=3, help="episodes of the exact policy that give the states")
    args = parser.parse_args()
    print(f"{'instance':30} {'K':>2} {'agent':9} {'decisions':>9} {'truncation':>10} {'approx.':>8} {'total':>8} "
          f"{'optimal':>7}")
    for spec in args.instances:
        for name in instance_names(spec):
            mdp = catalog.load(name)
            try:
                solver = solver_for(mdp)
            except AgentError as exc:
                print(f"{name:30} skipped: {exc}", flush=True)
                continue
            exact = build_agent("exact", mdp)                                   # the whole remaining horizon
            visits = [(state, mdp.horizon - t) for seed in range(args.episodes)
                      for t, state in enumerate(run_episode(mdp, exact, seed).states[:-1])]
            full = [solver.q_values(s, h) for s, h in visits]
            for k in (int(x) for x in args.lookaheads.split(",")):
                short = [solver.q_values(s, min(k, h)) for s, h in visits]
                cut = [int(np.argmax(q)) for q in short]
                truncation = np.mean([q.max() - q[a] for q, a in zip(full, cut, strict=True)])
                agree = np.mean([q.max() - q[a] <= REGRET_TOL for q, a in zip(full, cut, strict=True)])
                print(f"{name:30} {k:2d} {'exact@K':9} {len(visits):9d} {truncation:10.3f} {0.0:8.3f} "
                      f"{truncation:8.3f} {agree:7.2f}", flush=True)
                for agent_name in args.agents.split(","):
                    agent = build_agent(agent_name, mdp, lookahead=k)
                    agent.reset(0)
                    chosen = [agent.act(s, h) for s, h in visits]
                    approx = np.mean([q.max() - q[a] for q, a in zip(short, chosen, strict=True)])
                    total = [q.max() - q[a] for q, a in zip(full, chosen, strict=True)]
                    print(f"{name:30} {k:2d} {agent_name:9} {len(visits):9d} {truncation:10.3f} {approx:8.3f} "
                          f"{np.mean(total):8.3f} {np.mean(np.asarray(total) <= REGRET_TOL):7.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
