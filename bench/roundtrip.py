"""Per-step overhead of the planner daemon versus an in-process agent call, with the noop agent.

    .venv/bin/python bench/roundtrip.py [--instance crossing_traffic_inst_mdp__10] [--steps 2000] [--synthetic]

Starts ``ippc serve --agent noop`` as a subprocess on a free loopback port (``client.daemon.local``), replays the
states of noop episodes through a ``PlannerSession`` (state as fluent -> bool, the wire form the rddlsim bridge
uses, and as a list), and times the same ``agent.act`` calls in-process. Prints medians and 90th percentiles in
milliseconds; the overhead is the difference of the medians (target: <= 2 ms). ``--synthetic`` uses a random
98-variable boolean MDP instead of compiling the instance.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from client.daemon.local import LocalDaemon  # noqa: E402
from client.daemon.session import PlannerSession  # noqa: E402
from planner.agents import build_agent  # noqa: E402
from planner.mdp import FactoredMDP, RewardTerm, Transition  # noqa: E402
from planner.simulator import Simulator  # noqa: E402


def synthetic_mdp(n: int = 98, n_actions: int = 5, seed: int = 0) -> FactoredMDP:
    """``n`` boolean variables, each reading itself and one neighbour; single-fluent actions; horizon 40."""
    rng = np.random.default_rng(seed)
    fluents = tuple(f"move{k}" for k in range(1, n_actions))
    actions = np.zeros((n_actions, n_actions - 1), dtype=bool)
    actions[np.arange(1, n_actions), np.arange(n_actions - 1)] = True
    transitions = []
    for i in range(n):
        p = rng.uniform(0.05, 0.95, size=(2, 2, 1, 1))
        transitions.append(Transition((i, (i + 1) % n), np.zeros(n_actions), np.concatenate([1 - p, p], axis=-1)))
    reward = RewardTerm((0,), np.arange(n_actions), rng.normal(size=(2, n_actions)))
    return FactoredMDP(name="synthetic_98", domain="synthetic", state_names=tuple(f"x{i}" for i in range(n)),
                       cardinality=np.full(n, 2), action_fluents=fluents, actions=actions,
                       transitions=tuple(transitions), rewards=(reward,), init_state=np.zeros(n, dtype=int),
                       horizon=40).validate()


def states_of(mdp: FactoredMDP, steps: int) -> list[np.ndarray]:
    """States of noop episodes (seeds 0, 1, ...) until ``steps`` states are collected."""
    out: list[np.ndarray] = []
    seed = 0
    while len(out) < steps:
        sim = Simulator(mdp, seed)
        state = sim.reset()
        for t in range(mdp.horizon):
            out.append(state)
            state, _ = sim.step(state, 0, t)
        seed += 1
    return out[:steps]


def ms(values: list[float]) -> str:
    arr = 1000 * np.asarray(values)
    return f"median {np.median(arr):7.3f} ms   p90 {np.percentile(arr, 90):7.3f} ms"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="crossing_traffic_inst_mdp__10")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--synthetic", action="store_true", help="a synthetic 98-variable MDP, no compiler")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        if args.synthetic:
            mdp = synthetic_mdp()
            mdp.save(Path(tmp) / "mdp.npz")
            served = ["--mdp", str(Path(tmp) / "mdp.npz")]
        else:
            from planner.rddl import catalog

            mdp = catalog.load(args.instance)
            served = []
        with LocalDaemon(["--agent", "noop", "--workers", "1", "--planner-id", "bench", "--log-file",
                          str(Path(tmp) / "decisions.jsonl"), *served], log_path=Path(tmp) / "daemon.log") as daemon:
            states = states_of(mdp, args.steps)
            agent = build_agent("noop", mdp)
            local = []
            for k, state in enumerate(states):
                start = time.perf_counter()
                agent.act(state, mdp.horizon - k % mdp.horizon)
                local.append(time.perf_counter() - start)
            results = {}
            with PlannerSession(endpoint=daemon.endpoint, instance=mdp.name, agent="noop", timeout=60) as session:
                for form in ("dict", "list"):
                    remote, server = [], []
                    for k, state in enumerate(states):
                        t = k % mdp.horizon
                        if t == 0:
                            session.start_episode(k // mdp.horizon)
                        wire = dict(zip(mdp.state_names, map(bool, state), strict=True)) if form == "dict" else state
                        start = time.perf_counter()
                        reply = session.act(t, wire, mdp.horizon - t)
                        remote.append(time.perf_counter() - start)
                        server.append(reply.decision_seconds)
                    results[form] = (remote, server)
    print(f"{mdp.name}: {mdp.n_states} state fluents, {mdp.n_actions} actions, {args.steps} steps, noop agent")
    print(f"  in-process agent.act             {ms(local)}")
    for form, (remote, server) in results.items():
        overhead = float(np.median(remote) - np.median(local)) * 1000
        print(f"  daemon, state as {form:4}  client  {ms(remote)}   (daemon-side {ms(server)})")
        print(f"      overhead per step (median difference): {overhead:.3f} ms  (target <= 2 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
