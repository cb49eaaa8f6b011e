"""V*_40 from the initial state of every shipped instance the exact solver handles, into the leaderboard's optima table.

V*_H is the expected sum of R(s_t, a_t), t = 0..H-1, under the optimal policy from the instance's initial state
(H = the instance's horizon, 40 in IPPC 2011; no terminal reward), computed by the exact agent's factored backward
induction (``planner.agents.exact``) over the invariant-respecting states.

Writes ``client/results/data/ippc2011_exact_optima.csv`` (``domain,instance,optimum,states,cpu_seconds,command,
code_version``; ``client.results.tables.ippc2011_exact_optima`` reads the first three columns and
``ippc leaderboard --ceiling exact`` scores against them). Instances whose invariant-respecting state space exceeds
``--max-states`` are listed and skipped; the others are solved smallest first, one at a time. An instance that
needs more than ``--max-cpu`` process CPU seconds is abandoned (reported, nothing written), and the address space is
capped at ``--max-memory-gb`` (an instance that hits it is reported as out of memory). Resumable: rows already in
the output are kept and not recomputed; the file is rewritten after every instance. Progress: one line per instance
(value, states, CPU seconds, peak RSS) and, on instances above ``PROGRESS_STATES`` states, one line every 10 steps.

    python bench/exact_optima.py                                  # every instance up to 2^22 states
    python bench/exact_optima.py --instances sysadmin:1-4 --out /tmp/optima.csv
    python bench/exact_optima.py --list                           # sizes only, nothing solved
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

from client.results.runs import code_version  # noqa: E402
from planner.agents import AgentError  # noqa: E402
from planner.agents.exact import DEFAULT_MAX_STATES, ExactSolver  # noqa: E402
from planner.agents.exact_space import StateSpace  # noqa: E402
from planner.rddl import catalog  # noqa: E402

from common import instance_names  # noqa: E402

COLUMNS = ("domain", "instance", "optimum", "states", "cpu_seconds", "command", "code_version")
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "client" / "results" / "data" / "ippc2011_exact_optima.csv"
PROGRESS_STATES = 100_000


def read_rows(path: Path) -> dict[tuple[str, int], dict[str, str]]:
    """The rows already in the output, keyed by (domain, instance)."""
    if not path.exists():
        return {}
    with path.open() as fh:
        return {(row["domain"], int(row["instance"])): row for row in csv.DictReader(fh)}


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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", default="ippc2011", help="an ippc evaluate instance spec")
    parser.add_argument("--max-states", type=int, default=DEFAULT_MAX_STATES)
    parser.add_argument("--max-cpu", type=float, default=600.0, help="CPU seconds per instance before giving up")
    parser.add_argument("--max-memory-gb", type=float, default=8.0, help="address-space cap of this process")
    parser.add_argument("--list", action="store_true", help="print the state-space sizes and stop")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()

    cap = int(args.max_memory_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    rows = read_rows(args.out)
    sizes, skipped = {}, []
    for name in instance_names(args.instances):
        size = StateSpace(catalog.load(name), 2**200).size
        if size > args.max_states:
            skipped.append(f"{name}: 2^{math.log2(size):.1f} states, above --max-states {args.max_states}")
        else:
            sizes[name] = size
    todo = sorted((size, name) for name, size in sizes.items()
                  if (catalog.find(name).domain, catalog.find(name).index) not in rows)
    print(f"{len(sizes)} instances within {args.max_states} states, {len(sizes) - len(todo)} already in {args.out}, "
          f"{len(todo)} to solve; {len(skipped)} too large", flush=True)
    if args.list:
        for size, name in todo:
            print(f"  {name:32} {size:>9} states")
        for line in skipped:
            print(f"  skipped {line}")
        return 0
    command = " ".join(["python", "bench/exact_optima.py", *sys.argv[1:]])
    version = code_version()
    failed = []
    for _size, name in todo:
        files = catalog.find(name)
        try:
            result = solve(name, args.max_states, args.max_cpu)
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
            "cpu_seconds": f"{cpu:.1f}", "command": command, "code_version": version}
        write_rows(args.out, rows)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{name:32} V*_40 {value:14.6f}  states {states:>8}  CPU {cpu:7.1f} s  process peak RSS {peak:6.0f} MB",
              flush=True)
    for line in failed:
        print(f"not solved {line}")
    for line in skipped:
        print(f"skipped {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
