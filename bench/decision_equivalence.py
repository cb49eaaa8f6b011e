"""Do two versions of an agent (vilp, exact, vbp) decide alike? Same states, same order, same seeds; compare actions
and values.

Three steps, so that each version runs in its own interpreter (``PYTHONPATH`` pointing at a checkout of the other
version) on exactly the same input:

    python bench/decision_equivalence.py trajectories --db bench/evaluations/ippc2011_inst1/results.sqlite.gz \\
        --agent vilp --episodes 10 --own all:5,10 --lookaheads 9 --steps 20 --out traj.jsonl
    PYTHONPATH=/path/to/old python bench/decision_equivalence.py decide traj.jsonl --out old.jsonl
    python bench/decision_equivalence.py decide traj.jsonl --out new.jsonl
    python bench/decision_equivalence.py compare traj.jsonl old.jsonl new.jsonl

``trajectories``: the stored episodes of the agent's runs in a store (states, seed, options: every decision the
published evaluation made), and optionally the agent's own episodes on other instances (episode 0 of ``ippc
evaluate``'s seeds, first ``--steps`` steps) played by the version that runs this step. ``decide``: a fresh agent per
trajectory, reset with its seed, decides on its states in order (warm starts as in the episode); per decision the
action, the value the agent reports for it, solves and process CPU seconds (resumable). ``compare``: identical
actions, largest value difference, and for every differing action whether it is a tie: both actions' values (vilp:
LP values with every first action solved, no pruning; exact: Q-values) within ``TIE_TOL`` (relative) of the best.
VBP has no per-action values to recompute: ``decide`` records its action scores Tot(a_0) / eps (what it takes the
argmax of), and ``compare`` prints, for a differing action, each version's margin between the two actions (relative
to the best score): 0 up to ``Agent.break_tie``'s 1e-9 is a tie, broken by the seeded generator.

    python bench/decision_equivalence.py trajectories --agent vbp --own all:1,5,10 --lookaheads 9 --steps 4 \
        --out traj.jsonl
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from client.results.runs import episode_seed  # noqa: E402
from client.results.store import Store, encode_state  # noqa: E402
from planner.agents import build_agent  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.simulator import Simulator  # noqa: E402

from common import instance_names  # noqa: E402

TIE_TOL = 1e-6
VBP_TIE_TOL = 1e-9  # Agent.break_tie's tolerance


def stored_trajectories(db: Path, agent: str, episodes: int) -> list[dict[str, Any]]:
    """The first ``episodes`` ok episodes of every stored run of ``agent``, instance by instance."""
    with tempfile.TemporaryDirectory() as tmp:
        path = db
        if db.suffix == ".gz":
            path = Path(tmp) / db.stem
            with gzip.open(db, "rb") as src, path.open("wb") as dst:
                shutil.copyfileobj(src, dst)
        out = []
        with Store(path, create=False) as store:
            for run in store.runs():
                if run.key.agent != agent:
                    continue
                by_instance: dict[str, int] = {}
                for ep in store.episodes(run_id=run.id, status="ok"):
                    if by_instance.get(ep.instance, 0) >= episodes:
                        continue
                    by_instance[ep.instance] = by_instance.get(ep.instance, 0) + 1
                    steps = store.steps(ep.id)
                    options = json.loads(run.key.options)
                    if run.key.lookahead:
                        options["lookahead"] = run.key.lookahead
                    out.append({"id": f"run{run.id}/{ep.instance}/{ep.index}", "agent": agent, "instance": ep.instance,
                                "options": options,
                                "seed": ep.seed, "states": [encode_state(s.state) for s in steps],
                                "stored_actions": [s.action for s in steps]})
    return out


def own_trajectories(agent_name: str, spec: str, lookaheads: list[int], steps: int) -> list[dict[str, Any]]:
    """Episode 0 (``ippc evaluate``'s seed) of this version's agent on each instance and lookahead, ``steps`` steps."""
    out = []
    for name in instance_names(spec):
        mdp = catalog.load(name)
        seed = episode_seed(0, name, 0)
        for k in lookaheads:
            agent = build_agent(agent_name, mdp, lookahead=k)
            agent.reset(seed)
            sim = Simulator(mdp, seed)
            state, states, actions = sim.reset(), [], []
            for t in range(min(steps, mdp.horizon)):
                states.append(encode_state(state))
                actions.append(agent.act(state, mdp.horizon - t))
                state, _ = sim.step(state, actions[-1], t)
            out.append({"id": f"own/{name}/{k}", "agent": agent_name, "instance": name, "options": {"lookahead": k},
                        "seed": seed,
                        "states": states, "stored_actions": actions})
            print(f"own trajectory {name} K={k}: {len(states)} states", flush=True)
    return out


def decide(trajectories: Path, out: Path, extra: dict[str, Any] | None = None) -> None:
    """Decide on every trajectory, with the agent options ``extra`` over the trajectory's own."""
    from client.results.store import decode_state

    done = {json.loads(line)["id"] for line in out.read_text().splitlines()} if out.exists() else set()
    mdps: dict[str, Any] = {}
    for line in trajectories.read_text().splitlines():
        traj = json.loads(line)
        if traj["id"] in done:
            continue
        mdp = mdps.setdefault(traj["instance"], catalog.load(traj["instance"]))
        agent = build_agent(traj["agent"], mdp, **{**traj["options"], **(extra or {})})
        agent.reset(traj["seed"])
        rows = []
        for t, text in enumerate(traj["states"]):
            begin = time.process_time()
            action = agent.act(decode_state(text), mdp.horizon - t)
            cpu = time.process_time() - begin
            row = {"action": action, "value": agent.last.value, "cpu": cpu, "solves": agent.last.extra.get("solves", 0)}
            if traj["agent"] == "vbp":
                row["scores"] = vbp_scores(agent)
            rows.append(row)
        with out.open("a") as fh:
            fh.write(json.dumps({"id": traj["id"], "decisions": rows}) + "\n")
        cpu = [r["cpu"] for r in rows]
        print(f"{traj['id']:48} {len(rows):3d} decisions, median CPU {statistics.median(cpu):.3f} s, "
              f"max {max(cpu):.3f} s", flush=True)


def vbp_scores(agent: Any) -> list[float]:
    """(N_a,) the scores a VBP agent took the argmax of at its last decision: Tot(a_0) / eps."""
    scores = agent.kernel.action_scores(agent._previous) / agent.last.extra["eps"]
    return [float(x) for x in scores]


def vbp_margins(old: dict[str, Any], new: dict[str, Any]) -> tuple[float, float]:
    """Each version's margin, relative to its best score, of its own action over the other's (>= 0)."""
    a, b = old["action"], new["action"]
    so, sn = np.asarray(old["scores"]), np.asarray(new["scores"])
    return (float(so[a] - so[b]) / max(1.0, float(np.abs(so).max())),
            float(sn[b] - sn[a]) / max(1.0, float(np.abs(sn).max())))


def is_tie(mdp: Any, agent_name: str, options: dict[str, Any], state: np.ndarray, steps_left: int, a: int,
           b: int) -> tuple[bool, float]:
    """Whether first actions a and b are both optimal within ``TIE_TOL``: (tie, gap between their values)."""
    if agent_name == "vilp":
        agent = build_agent("vilp", mdp, **{**options, "prune": False, "solve_ties": True})
        values, _ = agent.lp_values(state, agent.lookahead_for(steps_left))
    else:
        agent = build_agent(agent_name, mdp, **options)
        values = agent.solver.q_values(state, agent.lookahead_for(steps_left))
    best = float(np.nanmax(values))
    tol = TIE_TOL * max(1.0, abs(best))
    return bool(values[a] >= best - tol and values[b] >= best - tol), float(abs(values[a] - values[b]))


def compare(trajectories: Path, old: Path, new: Path) -> int:
    from client.results.store import decode_state

    trajs = {t["id"]: t for t in map(json.loads, trajectories.read_text().splitlines())}
    olds = {d["id"]: d["decisions"] for d in map(json.loads, old.read_text().splitlines())}
    news = {d["id"]: d["decisions"] for d in map(json.loads, new.read_text().splitlines())}
    common = [i for i in trajs if i in olds and i in news]
    total = same = ties = stored_same = 0
    worst_value = 0.0
    cpu_old: dict[str, list[float]] = {}
    cpu_new: dict[str, list[float]] = {}
    problems: list[str] = []
    ties_seen: list[str] = []
    for i in common:
        traj = trajs[i]
        mdp = None
        for t, (o, n) in enumerate(zip(olds[i], news[i], strict=True)):
            total += 1
            stored_same += int(o["action"] == traj["stored_actions"][t])
            key = f"{traj['agent']} {traj['instance']}@{traj['options'].get('lookahead', '-')}"
            cpu_old.setdefault(key, []).append(o["cpu"])
            cpu_new.setdefault(key, []).append(n["cpu"])
            if o["action"] == n["action"]:
                same += 1
                if o["value"] is not None and n["value"] is not None:
                    worst_value = max(worst_value, abs(o["value"] - n["value"]) / max(1.0, abs(o["value"])))
                continue
            if traj["agent"] == "vbp":
                m_old, m_new = vbp_margins(o, n)
                tie = max(m_old, m_new) <= VBP_TIE_TOL
                ties += int(tie)
                (ties_seen if tie else problems).append(
                    f"{i} step {t}: old {o['action']} new {n['action']}, margins old {m_old:.3g} new {m_new:.3g}")
                continue
            mdp = mdp or catalog.load(traj["instance"])
            tie, gap = is_tie(mdp, traj["agent"], traj["options"], decode_state(traj["states"][t]), mdp.horizon - t,
                              o["action"], n["action"])
            ties += int(tie)
            if not tie:
                problems.append(f"{i} step {t}: old {o['action']} new {n['action']}, LP gap {gap:.3g}")
    print(f"{len(common)} trajectories, {total} decisions: {same} identical actions, {ties} differ within a tie "
          f"(TIE_TOL {TIE_TOL}), {len(problems)} differ otherwise; largest relative value difference on identical "
          f"actions {worst_value:.2e}; old version = stored action on {stored_same}")
    for line in ties_seen:
        print("  TIE:", line)
    for line in problems:
        print("  DIFFERENT:", line)
    print(f"\n{'agent instance@K':46} {'decisions':>9} {'old median':>10} {'new median':>10} {'old max':>8} "
          f"{'new max':>8} (process CPU s)")
    for key in sorted(cpu_old):
        a, b = cpu_old[key], cpu_new[key]
        print(f"{key:46} {len(a):9d} {statistics.median(a):10.3f} {statistics.median(b):10.3f} {max(a):8.2f} "
              f"{max(b):8.2f}")
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("trajectories")
    p.add_argument("--db", type=Path, help="a results store (.sqlite or .sqlite.gz)")
    p.add_argument("--agent", default="vilp", choices=("vilp", "exact", "vbp"))
    p.add_argument("--episodes", type=int, default=10, help="stored episodes per run and instance")
    p.add_argument("--own", help="instance spec for the agent's own episodes (e.g. all:5,10)")
    p.add_argument("--lookaheads", default="9")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("decide")
    p.add_argument("trajectories", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--options", type=json.loads, default=None,
                   help='agent options over the stored ones, as JSON (e.g. \'{"stop_bounds": true}\')')
    p = sub.add_parser("compare")
    p.add_argument("trajectories", type=Path)
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    args = parser.parse_args()
    if args.command == "trajectories":
        trajs = stored_trajectories(args.db, args.agent, args.episodes) if args.db else []
        if args.own:
            trajs += own_trajectories(args.agent, args.own, [int(k) for k in args.lookaheads.split(",")], args.steps)
        args.out.write_text("".join(json.dumps(t) + "\n" for t in trajs))
        print(f"wrote {len(trajs)} trajectories to {args.out}")
        return 0
    if args.command == "decide":
        decide(args.trajectories, args.out, args.options)
        return 0
    return compare(args.trajectories, args.old, args.new)


if __name__ == "__main__":
    sys.exit(main())
