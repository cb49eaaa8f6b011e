"""``ippc runs``: the stored runs of a results store, how their configs compare with today's agent defaults, and
``--relabel`` to rename them by those defaults after a change of defaults (so that ``--option`` names reach them)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from client.results.runs import RunReview
    from client.results.store import Store


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runs", help="list the stored runs and their configs against today's defaults",
                       description="List the runs of a results store: label, lookahead, episodes, code version, and "
                                   "the options whose stored values differ from today's defaults. A run is named by "
                                   "the options that differ from the defaults of the day it was created; after a "
                                   "change of defaults, --relabel renames every run by the options its stored config "
                                   "differs in today, so that naming those options with --option continues it.")
    p.add_argument("--db", type=Path, required=True, help="the SQLite results store")
    p.add_argument("--relabel", action="store_true",
                   help="rename the runs by today's defaults (one transaction; refused if two runs would share a "
                        "name); prints what changed")
    p.set_defaults(func=run_runs)


def run_runs(args: argparse.Namespace) -> int:
    from client.results.runs import relabel_plan, review_run
    from client.results.store import RunKey, Store

    with Store(args.db, create=False, readonly=not args.relabel) as store:
        reviews = [review_run(run) for run in store.runs()]
        print(runs_table(store, reviews))
        if not args.relabel:
            return 0
        plan = relabel_plan(reviews)
        if not plan:
            print("every run already carries its name under today's defaults: nothing changed")
            return 0
        store.relabel_runs(plan)
    for review in reviews:
        if review.run.id in plan:
            key = review.run.key
            print(f"run {review.run.id}: {key.label} -> {RunKey(key.agent, plan[review.run.id], 0).label}")
    print(f"relabelled {len(plan)} run{'' if len(plan) == 1 else 's'} in {args.db}")
    return 0


def runs_table(store: Store, reviews: list[RunReview] | None = None) -> str:
    """The stored runs: id, label, lookahead, episodes ok/cut/failed, code version, transport, times; below a run, the
    options whose stored values differ from today's defaults and the name it gets by them, when that differs."""
    from client.results.runs import review_run
    from client.results.store import RunKey

    reviews = reviews if reviews is not None else [review_run(run) for run in store.runs()]
    counts = store.episode_counts()
    lines = [f"{'run':>4}  {'agent':24} {'lookahead':>9} {'ok':>6} {'cut':>5} {'failed':>6}  {'code':18} "
             f"{'transport':10} created -> finished"]
    for review in reviews:
        run = review.run
        ok, cut, failed = counts.get(run.id, (0, 0, 0))
        lines.append(f"{run.id:>4}  {run.key.label:24} {run.key.lookahead or '-':>9} {ok:>6} {cut:>5} {failed:>6}  "
                     f"{run.code_version:18} {run.transport:10} {run.created} -> {run.finished or 'unfinished'}")
        notes = []
        if review.differences:
            notes.append("differs from today's defaults in " + ", ".join(
                f"{name}={json.dumps(value)} (default {json.dumps(default)})"
                for name, value, default in review.differences))
        if review.dropped:
            notes.append(f"stored options no longer declared: {', '.join(review.dropped)}")
        if review.renamed and review.name_now is not None:
            notes.append(f"named {RunKey(run.key.agent, review.name_now, 0).label} by today's defaults "
                         "('ippc runs --relabel' renames it)")
        if review.problem:
            notes.append(f"cannot be read under today's agents: {review.problem}")
        lines.extend(f"{'':6}{note}" for note in notes)
    return "\n".join(lines)
