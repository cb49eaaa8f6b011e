"""The regret of single THTS decisions at a fixed trial budget against an instance's exact reachable optimum.

For the first ``--steps`` states of the first ``--episodes`` episodes of a stored run (``DB:RUN_ID``), each
configuration (the competition preset plus ``--config`` options, a JSON list of option dicts) decides from a fresh
graph with ``--trials`` trials (no time limit, so the result does not depend on the machine's load), and the decision's
regret ``V*_k(s) - Q*_k(s, a)`` is taken from ``reachable_regret.ReachableOptimum``. Printed per configuration: the
mean regret per decision ± SE, the share of decisions with a regret, and the paired difference against the first
configuration. With ``--agent-seeds N`` every state is decided N times, with the agent's generator seeded 0..N-1
(how a decision varies with the search's own draws; the actions chosen are counted). A cheap screen of heuristics
(a few CPU minutes), not a substitute for played episodes: on recon_1 it ranked the full-horizon determinization
(``det_table``) last, as 30 played episodes did.

    python bench/decision_regret.py --run STORE.sqlite:1 --config '[{}, {"det_table": 500000, "max_depth": 12}]'
    python bench/decision_regret.py --instance skill_teaching_inst_mdp__10 --run STORE.sqlite:3 --episodes 1 \
        --steps 1 --agent-seeds 30 --trials 5000 --config '[{}, {"exploration": 0.3}]'
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections import Counter

import numpy as np
from reachable_regret import ReachableOptimum, _episodes

from planner.agents import build_agent, resolve_agent
from planner.rddl import catalog


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="recon_inst_mdp__1")
    parser.add_argument("--run", required=True, metavar="DB:RUN_ID", help="the stored run whose states are decided")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=12, help="first steps of every episode")
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--agent-seeds", type=int, default=1, help="decisions per state, agent seeds 0..N-1")
    parser.add_argument("--config", type=json.loads, default=[{}], help="JSON list of option dicts")
    args = parser.parse_args()
    mdp = catalog.load(args.instance)
    optimum = ReachableOptimum(mdp)
    episodes = _episodes(args.run, args.instance)
    states = [(step.t, step.state) for e in sorted(episodes)[:args.episodes] for step in episodes[e][2][:args.steps]]
    first = None
    for config in args.config:
        name, options = resolve_agent("competition", {**config, "seconds": 0, "trials": args.trials})
        agent = build_agent(name, mdp, **options)
        regrets, chosen = [], Counter[int]()
        for (t, state), seed in itertools.product(states, range(args.agent_seeds)):
            agent.reset(seed)
            action = agent.act(state, mdp.horizon - t)
            q = optimum.q(state, mdp.horizon - t)
            regrets.append(float(q.max() - q[action]))
            chosen[action] += 1
        r = np.array(regrets)
        first = r if first is None else first
        d = r - first
        print(f"{json.dumps(config)}: regret per decision {r.mean():.4f} ± {r.std(ddof=1) / np.sqrt(len(r)):.4f} "
              f"({len(r)} decisions, {np.mean(r > 1e-9):.0%} with a regret); paired against the first "
              f"{d.mean():+.4f} ± {d.std(ddof=1) / np.sqrt(len(d)):.4f}; actions chosen (action: times) "
              f"{dict(sorted(chosen.items()))}", flush=True)


if __name__ == "__main__":
    main()
