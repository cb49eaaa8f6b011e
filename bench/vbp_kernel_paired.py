"""Two VBP kernels in one process, decision by decision: this checkout's and another's ``vbp_kernels.py``.

Per instance, one episode (simulator seed 0) played by this checkout's VBP agent; at steps ``--start`` ..
``--start + --decisions - 1`` an agent whose kernel is the other file's (same graph, weight and mode) decides on the
same state right before, with this agent's generator state (so that ties break alike), so that both are timed
within seconds of each other (process CPU seconds; the machine may be shared). Prints per instance the median CPU
seconds of each, the median of the per-decision ratios, how many actions agree and, of those that differ, how many
are ties of this kernel (its two actions' scores Tot(a_0) / eps within ``Agent.break_tie``'s 1e-9, relative: the
seeded generator chose); appends every decision, with both kernels' scores, to ``--out`` (JSON lines; instances
already there are skipped). ``--other-constant NAME=VALUE`` sets a module constant of the other kernel (e.g. the
float32 threshold of an older one, ``FAST_EXP_SIZE``).

    python bench/vbp_kernel_paired.py --other /path/to/old/planner/agents/vbp_kernels.py \\
        --instances "all:10" --lookahead 9 --start 10 --decisions 5
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: BLAS threads only contend on a shared machine

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402

from planner.agents import build_agent  # noqa: E402
from planner.agents.vbp import VBPAgent  # noqa: E402
from planner.rddl import catalog  # noqa: E402
from planner.simulator import Simulator  # noqa: E402

from common import instance_names  # noqa: E402


def load_kernels(path: Path) -> ModuleType:
    """The module in ``path`` (a ``vbp_kernels.py``), under its own name."""
    spec = importlib.util.spec_from_file_location("other_vbp_kernels", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module                   # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


def with_kernel(agent: VBPAgent, kernels: ModuleType) -> VBPAgent:
    """``agent`` deciding with ``kernels.VBPKernel`` (no leaf: one kernel)."""
    agent.kernel = kernels.VBPKernel(agent.graph, agent.kernel.weight, agent.maxent)
    agent._kernels = {0: agent.kernel}
    return agent


def scores(agent: VBPAgent) -> list[float]:
    """(N_a,) what the agent took the argmax of at its last decision: Tot(a_0) / eps."""
    return [float(x) for x in agent.kernel.action_scores(agent._previous) / agent.last.extra["eps"]]


def is_tie(values: list[float], a: int, b: int, tol: float = 1e-9) -> bool:
    """Whether actions a and b score the same within ``tol`` relative (``Agent.break_tie``'s test)."""
    return abs(values[a] - values[b]) <= tol * max(1.0, abs(max(values)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--other", type=Path, required=True, help="the other checkout's vbp_kernels.py")
    parser.add_argument("--instances", default="all:1,10")
    parser.add_argument("--lookahead", type=int, default=9)
    parser.add_argument("--start", type=int, default=10)
    parser.add_argument("--decisions", type=int, default=5)
    parser.add_argument("--other-constant", action="append", default=[], help="NAME=VALUE (a number; repeatable)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/vbp_kernel_paired.jsonl"))
    args = parser.parse_args()
    other = load_kernels(args.other)
    for pair in args.other_constant:
        name, _, value = pair.partition("=")
        setattr(other, name, type(getattr(other, name))(float(value)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(line)["instance"] for line in args.out.read_text().splitlines()} if args.out.exists() else set()
    print(f"{'instance':32} {'other s':>8} {'this s':>8} {'ratio':>6} agree ties (median process CPU s per decision)")
    for name in instance_names(args.instances):
        if name in done:
            continue
        mdp = catalog.load(name)
        this = build_agent("vbp", mdp, lookahead=args.lookahead)
        them = build_agent("vbp", mdp, lookahead=args.lookahead)
        assert isinstance(them, VBPAgent)
        with_kernel(them, other)
        this.reset(0)
        them.reset(0)
        sim = Simulator(mdp, 0)
        state = sim.reset()
        rows = []
        for t in range(min(args.start + args.decisions, mdp.horizon)):
            steps_left = mdp.horizon - t
            if t >= args.start:
                them.rng.bit_generator.state = this.rng.bit_generator.state      # the same draws on the same ties
                begin = time.process_time()
                their_action = them.act(state, steps_left)
                their_cpu = time.process_time() - begin
            begin = time.process_time()
            action = this.act(state, steps_left)
            cpu = time.process_time() - begin
            if t >= args.start:
                rows.append({"step": t, "other_cpu": their_cpu, "cpu": cpu, "other_action": their_action,
                             "action": action, "other_value": them.last.value, "value": this.last.value,
                             "other_scores": scores(them), "scores": scores(this)})
            state, _ = sim.step(state, action, t)
        with args.out.open("a") as fh:
            fh.write(json.dumps({"instance": name, "lookahead": args.lookahead, "decisions": rows}) + "\n")
        ratio = statistics.median(r["other_cpu"] / r["cpu"] for r in rows)
        agree = sum(r["action"] == r["other_action"] for r in rows)
        ties = sum(r["action"] != r["other_action"] and is_tie(r["scores"], r["action"], r["other_action"])
                   for r in rows)
        print(f"{name:32} {statistics.median(r['other_cpu'] for r in rows):8.3f} "
              f"{statistics.median(r['cpu'] for r in rows):8.3f} {ratio:6.2f} {agree}/{len(rows)} {ties:4d}",
              flush=True)


if __name__ == "__main__":
    main()
