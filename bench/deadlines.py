"""How an anytime planner keeps per-step budgets through the daemon.

    .venv/bin/python bench/deadlines.py [--instance crossing_traffic_inst_mdp__10] [--agent vbp] \\
        [--budgets 0.05,0.2,1.0] [--steps 40]

For each budget, plays ``--steps`` steps of one episode through ``ippc serve --step-seconds BUDGET`` and prints the
median and maximum client-side decision time, the planner's own seconds and iterations, and how many steps fell
back to noop (a planner that overran the budget by more than the daemon's 0.5 s grace).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from client.daemon.local import LocalDaemon  # noqa: E402
from client.daemon.session import PlannerSession  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.simulator import Simulator  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="crossing_traffic_inst_mdp__10")
    parser.add_argument("--agent", default="vbp")
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--budgets", default="0.05,0.2,1.0")
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args()
    mdp = catalog.load(args.instance)
    print(f"{mdp.name}: {mdp.n_states} state fluents, {mdp.n_actions} actions; {args.agent} "
          f"lookahead {args.lookahead}, {args.steps} steps per budget")
    print(f"{'budget s':>9} {'client median':>14} {'client max':>11} {'planner median':>15} {'iterations':>11} "
          f"{'fallbacks':>9}")
    for budget in (float(b) for b in args.budgets.split(",")):
        with LocalDaemon(["--agent", args.agent, "--lookahead", str(args.lookahead), "--step-seconds", str(budget)]) \
                as daemon, PlannerSession(endpoint=daemon.endpoint, instance=mdp.name, agent=None, timeout=120) as s:
            sim = Simulator(mdp, 0)
            state = sim.reset()
            s.start_episode(0)
            client, planner, iterations, fallbacks = [], [], [], 0
            for t in range(min(args.steps, mdp.horizon)):
                start = time.perf_counter()
                reply = s.act(t, state, mdp.horizon - t)
                client.append(time.perf_counter() - start)
                if "fallback" in reply.diagnostics:
                    fallbacks += 1
                else:
                    planner.append(reply.diagnostics.get("seconds", np.nan))
                    iterations.append(reply.diagnostics.get("iterations", 0))
                state, _ = sim.step(state, reply.action_index, t)
        print(f"{budget:9.3f} {1000 * np.median(client):11.1f} ms {1000 * max(client):8.1f} ms "
              f"{1000 * np.median(planner) if planner else float('nan'):12.1f} ms "
              f"{np.median(iterations) if iterations else 0:11.0f} {fallbacks:9d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
