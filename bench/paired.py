"""Paired differences between stored runs: the same episodes (instance, index, hence the same simulator seed) played
by two runs, mean difference of their returns ± its standard error, per instance.

Runs are named as the store labels them with their lookahead (``vbp@9``, ``arollout@9``, ``vbp[iterations=40]@9``,
``noop``); ``--runs`` lists them. Episodes that only one of the two runs holds are left out of its comparison.

    python bench/paired.py --db results.sqlite --baseline vbp@9 --against arollout@9,sogbofa@9
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from client.results.store import Run, Store


def run_label(run: Run) -> str:
    return run.key.label + (f"@{run.key.lookahead}" if run.key.lookahead else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--baseline", help="the run the others are compared with")
    parser.add_argument("--against", default="", help="comma-separated runs (default: every other run)")
    parser.add_argument("--runs", action="store_true", help="list the runs and stop")
    args = parser.parse_args()
    with Store(args.db, create=False) as store:
        runs = {run_label(r): r for r in store.runs()}
        if args.runs or not args.baseline:
            print("\n".join(runs))
            return
        names = [n for n in args.against.split(",") if n] or [n for n in runs if n != args.baseline]
        for name in [args.baseline, *names]:
            if name not in runs:
                raise SystemExit(f"no run {name!r} in {args.db}; runs are {', '.join(runs)}")
        totals = {name: {(e.instance, e.index): e.total for e in store.episodes(runs[name].id, status="ok")}
                  for name in [args.baseline, *names]}
    base = totals[args.baseline]
    instances = sorted({inst for inst, _ in base})
    print(f"{'instance':<28} {'run':<24} {'n':>3} {'run mean':>9} {'baseline':>9} {'run - baseline':>16}")
    for inst in instances:
        for name in names:
            pairs = [(totals[name][k], base[k]) for k in base if k[0] == inst and k in totals[name]]
            if not pairs:
                continue
            diffs = [a - b for a, b in pairs]
            se = statistics.stdev(diffs) / len(diffs) ** 0.5 if len(diffs) > 1 else float("nan")
            print(f"{inst:<28} {name:<24} {len(pairs):>3} {statistics.fmean(a for a, _ in pairs):9.2f} "
                  f"{statistics.fmean(b for _, b in pairs):9.2f} {statistics.fmean(diffs):+8.2f} ± {se:5.2f}")


if __name__ == "__main__":
    main()
