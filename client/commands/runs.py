"""``ippc runs``: the stored runs of a results store, how their configs compare with today's agent defaults, and
``--relabel`` to rename them by those defaults after a change of defaults (so that ``--option`` names reach them);
``ippc runs copy`` copies whole runs into another store (``client.results.copy``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from planner.errors import UsageError

if TYPE_CHECKING:
    from client.results.runs import RunReview
    from client.results.store import Store


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runs", help="list the stored runs and their configs against today's defaults",
                       description="List the runs of a results store: label, lookahead, episodes, the hours their "
                                   "episodes took (wall seconds summed), code version, and the options whose stored "
                                   "values differ from today's defaults. A run is named by "
                                   "the options that differ from the defaults of the day it was created; after a "
                                   "change of defaults, --relabel renames every run by the options its stored config "
                                   "differs in today, so that naming those options with --option continues it.")
    p.add_argument("--db", type=Path, help="the SQLite results store (required unless copying)")
    p.add_argument("--relabel", action="store_true",
                   help="rename the runs by today's defaults (one transaction; refused if two runs would share a "
                        "name); prints what changed")
    p.set_defaults(func=run_runs)
    sub_runs = p.add_subparsers(dest="runs_command", metavar="copy")
    c = sub_runs.add_parser(
        "copy", help="copy whole runs into another store",
        description="Copy whole runs (the run, its episodes, their steps and diagnostics, the instances they refer "
                    "to) from one results store into another, in one transaction: on any error nothing is written. "
                    "Run and episode ids are remapped (the new ids are printed). A run whose name (agent, options, "
                    "lookahead) the destination already has is never overwritten or merged: the copy is refused. "
                    "Both stores must be at this code's schema version ('ippc runs --db STORE' upgrades an older "
                    "one).")
    c.add_argument("--from", dest="source", type=Path, required=True, metavar="SRC",
                   help="the store to copy from (only read)")
    c.add_argument("--to", dest="destination", type=Path, required=True, metavar="DST",
                   help="the store to copy into (created if missing)")
    c.add_argument("--run", dest="run_ids", type=int, action="append", required=True, metavar="ID",
                   help="id of a run of SRC to copy (repeatable; see 'ippc runs --db SRC')")
    c.set_defaults(func=run_copy)


def run_copy(args: argparse.Namespace) -> int:
    from client.results.copy import copy_runs

    if args.db is not None or args.relabel:
        raise UsageError("ippc runs copy takes --from SRC and --to DST, not --db or --relabel")
    copied = copy_runs(args.source, args.destination, args.run_ids)
    for run in copied:
        name = run.label + (f"@{run.lookahead}" if run.lookahead else "")
        print(f"run {run.source_id} ({name}) of {args.source} -> run {run.id} of {args.destination}: "
              f"{run.episodes} episodes, {run.steps} steps"
              + ("" if run.finished else " (the run is not marked finished in the source: the episodes stored so far)"))
    print(f"copied {len(copied)} run{'' if len(copied) == 1 else 's'} ({sum(r.episodes for r in copied)} episodes, "
          f"{sum(r.steps for r in copied)} steps) into {args.destination} in one transaction; check them with "
          f"'ippc replay --db {args.destination} --run ID --verify'")
    return 0


def run_runs(args: argparse.Namespace) -> int:
    from client.results.runs import relabel_plan, review_run
    from client.results.store import RunKey, Store

    if args.db is None:
        raise UsageError("ippc runs: give --db STORE (or 'ippc runs copy --from SRC --to DST --run ID')")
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
    """The stored runs: id, label, lookahead, episodes ok/cut/failed, the hours their episodes took (wall seconds
    summed), code version, transport, times; below a run, the
    options whose stored values differ from today's defaults and the name it gets by them, when that differs."""
    from client.results.runs import review_run
    from client.results.store import RunKey

    reviews = reviews if reviews is not None else [review_run(run) for run in store.runs()]
    counts, hours = store.episode_counts(), store.episode_hours()
    lines = [f"{'run':>4}  {'agent':24} {'lookahead':>9} {'ok':>6} {'cut':>5} {'failed':>6} {'hours':>7}  "
             f"{'code':18} {'transport':10} created -> finished"]
    for review in reviews:
        run = review.run
        ok, cut, failed = counts.get(run.id, (0, 0, 0))
        lines.append(f"{run.id:>4}  {run.key.label:24} {run.key.lookahead or '-':>9} {ok:>6} {cut:>5} {failed:>6} "
                     f"{hours.get(run.id, 0.0):7.2f}  {run.code_version:18} {run.transport:10} {run.created} -> "
                     f"{run.finished or 'unfinished'}")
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
