"""V*_40 from the initial state of every shipped instance the exact solver handles, into the leaderboard's optima table.

V*_H is the expected sum of R(s_t, a_t), t = 0..H-1, under the optimal policy from the instance's initial state
(H = the instance's horizon, 40 in IPPC 2011; no terminal reward), computed by the exact agent's factored backward
induction (``planner.agents.exact``) over the invariant-respecting states.

Writes ``client/results/data/ippc2011_exact_optima.csv`` (``domain,instance,optimum,states,cpu_seconds,command,
code_version``; ``client.results.tables.ippc2011_exact_optima`` reads the first three columns and
``ippc leaderboard --ceiling exact`` scores against them). Instances whose invariant-respecting state space exceeds
``--max-states`` are listed and skipped, or with ``--reachable`` solved over the states reachable from the initial one
(``bench/reachable_regret.py``'s ``ReachableOptimum``, boolean instances only) where there are at most
``--max-states`` of them (recon_1: 2^31 invariant-respecting states, 468,512 reachable); the ``space`` column says
which states a row's value and ``states`` count are over (``invariant`` or ``reachable``). The others are solved
smallest first, one at a time. An instance that needs more than ``--max-cpu`` process CPU seconds is abandoned
(reported, nothing written), and the address space is
capped at ``--max-memory-gb`` (an instance that hits it is reported as out of memory). Resumable: rows already in
the output are kept and not recomputed; the file is rewritten after every instance. Progress: one line per instance
(value, states, CPU seconds, peak RSS) and, on instances above ``PROGRESS_STATES`` states, one line every 10 steps.

    python bench/exact_optima.py                                  # every instance up to 2^22 states
    python bench/exact_optima.py --instances sysadmin:1-4 --out /tmp/optima.csv
    python bench/exact_optima.py --list                           # sizes only, nothing solved
    python bench/exact_optima.py --reachable                      # also the larger ones with few reachable states
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from reachable_regret import ReachableOptimum  # noqa: E402

from client.results.runs import code_version  # noqa: E402
from planner.agents import AgentError  # noqa: E402
from planner.agents.exact import DEFAULT_MAX_STATES, ExactSolver  # noqa: E402
from planner.agents.exact_space import StateSpace  # noqa: E402
from planner.rddl import catalog  # noqa: E402

from common import instance_names  # noqa: E402

COLUMNS = ("domain", "instance", "optimum", "states", "space", "cpu_seconds", "command", "code_version")
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "client" / "results" / "data" / "ippc2011_exact_optima.csv"
PROGRESS_STATES = 100_000


def read_rows(path: Path) -> dict[tuple[str, int], dict[str, str]]:
    """The rows already in the output, keyed by (domain, instance)."""
    if not path.exists():
        return {}
    with path.open() as fh:
        return {(row["domain"], int(row["instance"])): {"space": "invariant", **row} for row in csv.DictReader(fh)}


def write_rows(path: Path, rows: dict[tuple[str, int], dict[str, str]]) -> None:
    """Rewrite the output (sorted by domain and instance) through a temporary file, so a kill never truncates it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, COLUMNS, lineterminator="\n")
        writer.writeheader()
        for key in sorted(rows):
            writer.writerow(rows[key])
    tmp.replace(path)


def solve(name: str, max_states: int, max_cpu: float) -> tuple[float, int, float] | str:
    """(V*_H from the initial state, states, CPU seconds) of instance ``name``, or why it was abandoned."""
    mdp = catalog.load(name)
    begin = time.process_time()
    solver = ExactSolver(mdp, max_states)
    for steps in range(1, mdp.horizon + 1):
        solver.value_table(steps)
        cpu = time.process_time() - begin
        if solver.space.size > PROGRESS_STATES and steps % 10 == 0:
            print(f"  {name}: {steps}/{mdp.horizon} steps, CPU {cpu:.0f} s", flush=True)
        if cpu > max_cpu and steps < mdp.horizon:
            return f"abandoned after {steps}/{mdp.horizon} steps and {cpu:.0f} CPU s (--max-cpu {max_cpu:g})"
    value = float(solver.value_table(mdp.horizon)[solver.space.index(mdp.init_state)])
    return value, solver.space.size, time.process_time() - begin


def solve_reachable(name: str, max_states: int, max_cpu: float) -> tuple[float, int, float] | str:
    """(V*_H from the initial state over its reachable states, their number, CPU seconds), or why not."""
    begin = time.process_time()
    try:
        opt = ReachableOptimum(catalog.load(name), max_states=max_states, max_cpu=max_cpu)
    except ValueError as exc:                  # TooLarge, or not a boolean MDP without intermediates
        return f"not over its reachable states: {exc}"
    return opt.value0, opt.states, time.process_time() - begin


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", default="ippc2011", help="an ippc evaluate instance spec")
    parser.add_argument("--max-states", type=int, default=DEFAULT_MAX_STATES)
    parser.add_argument("--max-cpu", type=float, default=600.0, help="CPU seconds per instance before giving up")
    parser.add_argument("--max-memory-gb", type=float, default=8.0, help="address-space cap of this process")
    parser.add_argument("--list", action="store_true", help="print the state-space sizes and stop")
    parser.add_argument("--reachable", action="store_true",
                        help="solve the instances above --max-states over their reachable states where they are few")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()

    cap = int(args.max_memory_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    rows = read_rows(args.out)
    sizes, skipped, large = {}, [], []
    for name in instance_names(args.instances):
        size = StateSpace(catalog.load(name), 2**200).size
        if size > args.max_states:
            skipped.append(f"{name}: 2^{math.log2(size):.1f} states, above --max-states {args.max_states}")
            large.append((size, name))
        else:
            sizes[name] = size

    def missing(name: str) -> bool:
        return (catalog.find(name).domain, catalog.find(name).index) not in rows

    todo = sorted((size, name, "invariant") for name, size in sizes.items() if missing(name))
    done = len(sizes) - len(todo)
    if args.reachable:
        todo += sorted((size, name, "reachable") for size, name in large if missing(name))
        skipped = []
    print(f"{len(sizes)} instances within {args.max_states} states, {done} already in {args.out}, "
          f"{len(todo)} to solve; {len(large)} too large" + (" (to try over their reachable states)" * args.reachable),
          flush=True)
    if args.list:
        for size, name, space in todo:
            print(f"  {name:32} {size:>9} invariant-respecting states"
                  + (" (to try over its reachable states)" if space == "reachable" else ""))
        for line in skipped:
            print(f"  skipped {line}")
        return 0
    command = " ".join(["python", "bench/exact_optima.py", *sys.argv[1:]])
    version = code_version()
    failed = []
    for _size, name, space in todo:
        files = catalog.find(name)
        try:
            if space == "invariant":
                result = solve(name, args.max_states, args.max_cpu)
            else:
                result = solve_reachable(name, args.max_states, args.max_cpu)
        except MemoryError:
            result = f"out of memory (--max-memory-gb {args.max_memory_gb:g})"
        except AgentError as exc:
            result = str(exc)
        if isinstance(result, str):
            failed.append(f"{name}: {result}")
            print(f"{name:32} {result}", flush=True)
            continue
        value, states, cpu = result
        rows[(files.domain, files.index)] = {
            "domain": files.domain, "instance": str(files.index), "optimum": repr(value), "states": str(states),
            "space": space, "cpu_seconds": f"{cpu:.1f}", "command": command, "code_version": version}
        write_rows(args.out, rows)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{name:32} V*_40 {value:14.6f}  states {states:>8} ({space})  CPU {cpu:7.1f} s  "
              f"process peak RSS {peak:6.0f} MB", flush=True)
    for line in failed:
        print(f"not solved {line}")
    for line in skipped:
        print(f"skipped {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
