"""Paired differences between stored runs: the same episodes (instance, index, hence the same simulator seed) played
by two runs, mean difference of their returns ± its standard error, per instance.

Runs are named as the store labels them with their lookahead (``vbp@9``, ``arollout@9``, ``vbp[iterations=40]@9``,
``noop``); ``--runs`` lists them. Episodes that only one of the two runs holds are left out of its comparison. With
several ``--db`` (runs played into separate stores on the same seeds), the runs of all of them are compared; a name
held by more than one store is prefixed by its store's file name (``results.sqlite:vbp@9``).

    python bench/paired.py --db results.sqlite --baseline vbp@9 --against arollout@9,sogbofa@9
    python bench/paired.py --db results.sqlite --db mine.sqlite --baseline sogbofa@9
"""

from __future__ import annotations

import argparse
import itertools
import re
import statistics
from pathlib import Path

from client.results.store import Run, Store


def run_label(run: Run) -> str:
    return run.key.label + (f"@{run.key.lookahead}" if run.key.lookahead else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", type=Path, action="append", required=True, help="a store (repeatable)")
    parser.add_argument("--baseline", help="the run the others are compared with")
    parser.add_argument("--against", default="", help="comma-separated runs (default: every other run; a comma "
                        "inside a name's brackets is the name's)")
    parser.add_argument("--runs", action="store_true", help="list the runs and stop")
    args = parser.parse_args()
    labels = [[(run_label(r), r) for r in _runs(db)] for db in args.db]
    counts: dict[str, int] = {}
    for label, _ in itertools.chain.from_iterable(labels):
        counts[label] = counts.get(label, 0) + 1
    runs = {(label if counts[label] == 1 else f"{db.name}:{label}"): (db, run)
            for db, held in zip(args.db, labels, strict=True) for label, run in held}
    if args.runs or not args.baseline:
        print("\n".join(runs))
        return
    names = [n for n in re.split(r",(?![^\[]*\])", args.against) if n] or [n for n in runs if n != args.baseline]
    for name in [args.baseline, *names]:
        if name not in runs:
            raise SystemExit(f"no run {name!r} in {', '.join(map(str, args.db))}; runs are {', '.join(runs)}")
    totals = {name: _totals(*runs[name]) for name in [args.baseline, *names]}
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


def _runs(db: Path) -> list[Run]:
    with Store(db, create=False) as store:
        return list(store.runs())


def _totals(db: Path, run: Run) -> dict[tuple[str, int], float]:
    """``{(instance, episode index): total}`` of the run's finished episodes."""
    with Store(db, create=False) as store:
        episodes = store.episodes(run.id, status="ok")
        return {(e.instance, e.index): float(e.total) for e in episodes if e.total is not None}


if __name__ == "__main__":
    main()
