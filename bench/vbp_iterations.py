"""VBP's decision over its message updates, against the exact optimum: why do more updates choose worse?

States are the ones met in episodes played by ``--policy`` (vbp options, ``ippc evaluate``'s seed rule). On every
state each ``--config`` (vbp options; ``tol=0`` unless given, so every run lasts ``iterations`` updates) is run once,
and after every flooding update the slice-0 action argmax is read. Against the exact tables (``planner.agents.exact``,
small instances only) the bench prints, at checkpoints, per configuration:

* ``regret``: mean over states of max_a Q*_H(s, a) - Q*_H(s, a_it) with H the steps left (the true loss of the
  decision an agent stopping at update ``it`` would make);
* ``regret@K``: the same against Q*_K, the exact optimum of VBP's own window (K = the lookahead): a loss here is
  VBP failing its window problem, a loss only in ``regret`` is the window's objective being the wrong one;
* ``=exact@K``: the fraction of states where the argmax is exact@K's action;
* ``flips``: the mean number of argmax changes in the ``--flip-window`` updates up to the checkpoint (oscillation);
* ``delta``: the median of the largest message change of the update (the ``tol`` criterion);
* ``eps``: the smoothing at that update;
* ``avg-regret``: ``regret`` of the argmax of the action scores averaged over the ``--flip-window`` last updates;

and, for a stopping rule "eps final and the argmax unchanged for W updates" (vbp's option ``hold``), the mean update
it stops at and the regret of its decision.

What it showed on elevators_inst_mdp__1 at lookahead 9 (80 states of 2 episodes of the defaults, ``--policy ""``):
at eps 0.01 no flooding run converges (median largest change 0.1-0.8 with damping 0.8, 0.9 or 0.95) and the
argmax alternates in step across the states, so the regret of stopping at a fixed update is a lottery on the
phase: 0.003 at update 85 and 125, 0.467 at update 100 (the defaults' stop; 12% of the decisions exact@K's), and
the same for anneal 30 (0.003 at 40, 0.467 at 60). The held-argmax rule stops at 79-96 with regret 0.003.

    python bench/vbp_iterations.py --instance elevators_inst_mdp__1 --episodes 2 \\
        --config a30:iterations=200,anneal=30 --config a75:iterations=200,anneal=75
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: BLAS threads only contend on a shared machine

import argparse
import statistics

import numpy as np

from client.results.runs import episode_seed
from planner.agents import build_agent
from planner.agents.exact import solver_for
from planner.agents.vbp import VBPAgent
from planner.agents.vbp_kernels import Messages
from planner.rddl import catalog
from planner.simulator import Simulator


def options_of(text: str) -> tuple[str, dict[str, str]]:
    """``NAME:key=value,...`` -> (NAME, options)."""
    name, _, rest = text.partition(":")
    return name, dict(pair.split("=", 1) for pair in filter(None, rest.split(",")))


def visited_states(instance: str, policy: dict[str, str], lookahead: int, episodes: int,
                   seed: int) -> list[tuple[np.ndarray, int]]:
    """(state (n,), steps left) of every decision of ``episodes`` episodes played by vbp with ``policy``."""
    mdp = catalog.load(instance)
    out = []
    for e in range(episodes):
        s = episode_seed(seed, instance, e)
        agent = build_agent("vbp", mdp, lookahead=lookahead, **policy)
        agent.reset(s)
        sim = Simulator(mdp, s)
        state = sim.reset()
        for t in range(mdp.horizon):
            out.append((state, mdp.horizon - t))
            state, _ = sim.step(state, agent.act(state, mdp.horizon - t), t)
    return out


Trace = tuple[list[np.ndarray], list[float], list[float]]


def trace(agent: VBPAgent, state: np.ndarray, steps_left: int) -> Trace:
    """The slice-0 action scores (N_a,), the change and eps after every update of one decision."""
    actions: list[np.ndarray] = []
    deltas: list[float] = []
    eps: list[float] = []

    def record(msg: Messages, tau: float) -> None:
        actions.append(agent.kernel.action_scores(msg).copy())
        deltas.append(msg.delta)
        eps.append(tau)

    agent.on_update = record
    agent.act(state, steps_left)
    return actions, deltas, eps


def stable_stop(scores: list[np.ndarray], eps: list[float], window: int) -> int:
    """The first update count at which eps is final and the argmax has not changed in the last ``window`` updates
    (the last update when that never happens)."""
    final = eps[-1]
    argmaxes = [int(np.argmax(x)) for x in scores]
    for c in range(window, len(argmaxes) + 1):
        if eps[c - 1] <= final and len(set(argmaxes[c - window:c])) == 1:
            return c
    return len(argmaxes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="elevators_inst_mdp__1")
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="iterations=40,anneal=30", help="vbp options of the state-visiting "
                        "episodes, key=value,...")
    parser.add_argument("--config", action="append", default=[], help="NAME:key=value,... (repeatable)")
    parser.add_argument("--checkpoints", default="10,20,30,40,50,60,75,100,150,200")
    parser.add_argument("--flip-window", type=int, default=10)
    args = parser.parse_args()
    mdp = catalog.load(args.instance)
    solver = solver_for(mdp)
    policy = dict(pair.split("=", 1) for pair in filter(None, args.policy.split(",")))
    states = visited_states(args.instance, policy, args.lookahead, args.episodes, args.seed)
    q_true = [solver.q_values(s, k) for s, k in states]
    q_window = [solver.q_values(s, min(k, args.lookahead)) for s, k in states]
    exact_k = [int(np.argmax(q)) for q in q_window]
    checkpoints = [int(c) for c in args.checkpoints.split(",")]
    print(f"{args.instance}, lookahead {args.lookahead}: {len(states)} states from {args.episodes} episodes of "
          f"vbp {args.policy}; exact@{args.lookahead} mean regret (true) "
          f"{np.mean([q.max() - q[a] for q, a in zip(q_true, exact_k, strict=True)]):.3f}", flush=True)
    for text in args.config or ["defaults:"]:
        name, options = options_of(text)
        options.setdefault("tol", "0")
        runs = []
        for s, k in states:
            agent = build_agent("vbp", mdp, lookahead=args.lookahead, **options)
            assert isinstance(agent, VBPAgent)
            runs.append(trace(agent, s, k))
        print(f"\n{name} ({text.partition(':')[2] or 'defaults'}, tol={options['tol']})")
        print(f"  {'update':>6}  {'regret':>7}  {'regret@K':>8}  {'=exact@K':>8}  {'flips':>5}  {'delta':>8}  "
              f"{'eps':>6}  {'avg-regret':>10}")
        for c in checkpoints:
            if not all(len(a) >= c for a, _, _ in runs):
                break
            acts = [int(np.argmax(a[c - 1])) for a, _, _ in runs]
            averaged = [int(np.argmax(np.mean(a[max(0, c - args.flip_window):c], axis=0))) for a, _, _ in runs]
            regret = [q.max() - q[a] for q, a in zip(q_true, acts, strict=True)]
            regret_avg = [q.max() - q[a] for q, a in zip(q_true, averaged, strict=True)]
            regret_k = [q.max() - q[a] for q, a in zip(q_window, acts, strict=True)]
            same = np.mean([a == b for a, b in zip(acts, exact_k, strict=True)])
            lo = max(0, c - args.flip_window)
            argmaxes = [[int(np.argmax(x)) for x in a[lo:c]] for a, _, _ in runs]
            flips = np.mean([sum(x != y for x, y in zip(a[:-1], a[1:], strict=True)) for a in argmaxes])
            delta = statistics.median(d[c - 1] for _, d, _ in runs)
            print(f"  {c:6d}  {np.mean(regret):7.3f}  {np.mean(regret_k):8.3f}  {same:8.2f}  {flips:5.2f}  "
                  f"{delta:8.2e}  {runs[0][2][c - 1]:6.3f}  {np.mean(regret_avg):10.3f}", flush=True)
        for window in (5, 10, 20):
            stops = [stable_stop(a, e, window) for a, _, e in runs]
            regret = [q.max() - q[int(np.argmax(a[c - 1]))]
                      for q, (a, _, _), c in zip(q_true, runs, stops, strict=True)]
            print(f"  stop once eps is final and the action held {window} updates: mean stop {np.mean(stops):.1f}, "
                  f"regret {np.mean(regret):.3f}", flush=True)


if __name__ == "__main__":
    main()
