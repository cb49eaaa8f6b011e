"""The IPPC 2014 and 2018 domains at a glance: size, compile cost and how the planners play them (issue 13).

For every instance of ``--instances`` (``ippc evaluate``'s specs: ``ippc2014:1,5 ippc2018:1,5``) it compiles the
instance in this process and prints one markdown row: the state variables (booleans, and the multi-valued ones by
cardinality), the intermediate variables, the candidate joint actions, the CPU seconds of the compilation, and the
mean ± standard error of every run of ``--db`` on that instance (``noop``, ``random``, ``vbp@4``, ``arollout@9``
by default). An instance that does not compile gets its error instead of a row; a run that refused the instance
(an agent that does not take its MDP) shows ``-``.

The returns come from an evaluation store, played with the evaluation's seed rule (so every run pairs):

    ippc evaluate --local --agents noop,random --episodes 10 --instances ippc2014:1,5 ippc2018:1,5 --db beyond.sqlite
    ippc evaluate --local --agents vbp --lookahead 4 --episodes 10 --instances ... --db beyond.sqlite
    ippc evaluate --local --agents arollout --lookahead 9 --episodes 10 --instances ... --db beyond.sqlite
    python bench/beyond2011.py --db beyond.sqlite --instances ippc2014:1,5 ippc2018:1,5

``--db`` takes several stores (a run label played on other instances by newer code, in its own store); a label
with episodes on the same instance in two of them is an error, never a silent merge.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import statistics
import time
from collections import Counter
from pathlib import Path

from client.results.instances import parse_instance_spec
from client.results.store import Store
from planner.errors import IPPCError
from planner.mdp import FactoredMDP
from planner.rddl import catalog

DEFAULT_RUNS = ("noop", "random", "vbp@4", "arollout@9")


def state_summary(mdp: FactoredMDP) -> str:
    """``"40 bool"``, or ``"30 bool + 2×4 + 1×5"`` with the multi-valued variables counted by cardinality."""
    counts = Counter(int(c) for c in mdp.cardinality)
    parts = [f"{counts.pop(2)} bool"] if 2 in counts else []
    parts += [f"{k}×{c}" for c, k in sorted(counts.items())]
    return " + ".join(parts)


def run_means(db: Path, labels: tuple[str, ...]) -> dict[tuple[str, str], list[float]]:
    """(run label, instance) -> the returns of its finished episodes, for the runs of ``db`` named in ``labels``."""
    out: dict[tuple[str, str], list[float]] = {}
    with Store(db, create=False, readonly=True) as store:
        for run in store.runs():
            label = run.key.label + (f"@{run.key.lookahead}" if run.key.lookahead else "")
            if label not in labels:
                continue
            for episode in store.episodes(run.id, status="ok"):
                if episode.total is not None:
                    out.setdefault((label, episode.instance), []).append(episode.total)
    return out


def cell(returns: list[float] | None) -> str:
    if not returns:
        return "-"
    if len(returns) == 1:
        return f"{returns[0]:.1f} (1)"
    return f"{statistics.fmean(returns):.1f} ± {statistics.stdev(returns) / len(returns) ** 0.5:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", nargs="+", default=["ippc2014:1,5", "ippc2018:1,5"])
    parser.add_argument("--db", type=Path, nargs="+", default=[],
                        help="the evaluation stores of the runs (none: sizes only)")
    parser.add_argument("--runs", default=",".join(DEFAULT_RUNS), help="run labels, comma-separated")
    args = parser.parse_args()
    labels = tuple(r for r in args.runs.split(",") if r)
    returns: dict[tuple[str, str], list[float]] = {}
    for db in args.db:
        found = run_means(db, labels)
        if clash := sorted(set(found) & set(returns)):
            label, instance = clash[0]
            parser.error(f"{label} has episodes on {instance} in {db} and in an earlier --db")
        returns.update(found)
    names = [ref.source for spec in args.instances for ref in parse_instance_spec(spec)]
    print("| instance | state vars | intermediates | candidates | compile CPU s | " + " | ".join(labels) + " |")
    print("|---|---|---|---|---|" + "---|" * len(labels))
    for name in names:
        start = time.process_time()
        try:
            mdp = catalog.load(name)
        except IPPCError as exc:
            print(f"| {name} | does not compile: {str(exc).splitlines()[0]} |")
            continue
        seconds = time.process_time() - start
        noop = "" if not mdp.actions[0].any() else " (no noop)"
        row = [name, state_summary(mdp), str(len(mdp.intermediates)), f"{mdp.n_actions}{noop}", f"{seconds:.1f}"]
        row += [cell(returns.get((label, name))) for label in labels]
        print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
