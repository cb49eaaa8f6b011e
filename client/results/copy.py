"""``ippc runs copy``: whole runs from one results store into another, in one transaction.

A run is copied with everything it has: its row (key, config, code version, machine, times), every episode (``ok``,
``cut`` and ``failed``, with seeds, returns, errors and final states), every step with its diagnostics, and the
instance records its episodes refer to. The rules:

* **All or nothing.** Every row is written inside one ``BEGIN IMMEDIATE`` transaction of the destination, which
  commits only when everything was written and ``PRAGMA foreign_key_check`` finds nothing; any error rolls it back.
  A destination the copy created is removed again when the copy fails.
* **Never overwrite, never merge.** A run is named by (agent, options, lookahead), the store's UNIQUE key: if the
  destination already has a run of that name the copy is refused, whatever its config or episodes, and nothing is
  copied. An instance the destination already records must have the same fingerprint (it compiles to the same MDP);
  otherwise the copy is refused too.
* **Ids are remapped.** Runs and episodes get fresh ids in the destination (its own counters), and the copied
  episodes and steps refer to those; nothing else changes, so ``ippc replay --verify`` replays the copies exactly as
  it replays the originals.
* **One schema.** Both stores must be at this code's schema version: the source is never written (not even
  upgraded), and a destination is not upgraded behind the user's back; ``ippc runs --db STORE`` upgrades an older
  store in place, and a newer one needs newer code.

The columns copied are read from the source's own table definitions, so a column added by a later schema version is
copied without this module knowing it.
"""

from __future__ import annotations

import os
import sqlite3
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from client.results.store import SCHEMA_VERSION, Run, Store, StoreError, schema_version
from planner.errors import UsageError


@dataclass(frozen=True)
class CopiedRun:
    """One copied run: its id in the source and in the destination, its name, what it brought along, and whether
    the source had marked it finished (an unfinished run is copied with the episodes stored so far)."""

    source_id: int
    id: int
    label: str
    lookahead: int
    episodes: int
    steps: int
    finished: bool


def _require_current(path: Path, role: str) -> None:
    version = schema_version(path)
    if version != SCHEMA_VERSION:
        raise StoreError(f"the {role} store {path} has schema version {version}, this code reads and writes version "
                         f"{SCHEMA_VERSION}; a copy needs both stores at version {SCHEMA_VERSION}: run 'ippc runs "
                         f"--db {path}' once (opening a store upgrades it in place), then copy again")


def _columns(conn: sqlite3.Connection, table: str, skip: tuple[str, ...]) -> list[str]:
    """The columns of ``table`` in the store of ``conn``, in table order, without ``skip``."""
    return [row[1] for row in conn.execute(f"PRAGMA table_info({table})") if row[1] not in skip]


def _remove_store(path: Path) -> None:
    """Delete a store this copy created (and SQLite's files beside it)."""
    for name in (path.name, path.name + "-wal", path.name + "-shm"):
        try:
            os.unlink(path.with_name(name))
        except FileNotFoundError:
            pass


def copy_runs(source: Path, destination: Path, run_ids: Sequence[int]) -> list[CopiedRun]:
    """Copy the runs ``run_ids`` of ``source`` into ``destination`` (created if missing), all in one transaction;
    returns what was copied, in the order given (a run named twice is copied once). ``StoreError`` (nothing
    written) for an unknown run, a run name or an instance the destination already holds differently, a schema
    version other than this code's, or the same file on both sides."""
    ids = list(dict.fromkeys(run_ids))
    if not ids:
        raise UsageError("give at least one --run to copy")
    source, destination = Path(source), Path(destination)
    _require_current(source, "source")
    created = not destination.exists()
    if not created:
        if os.path.samefile(source, destination):
            raise StoreError(f"{source} is both the source and the destination; copy into another store")
        _require_current(destination, "destination")
    with Store(source, create=False, readonly=True) as src:
        runs = [src.run(i) for i in ids]  # an unknown id: StoreError listing the runs there are
        try:
            with Store(destination) as dst:
                return _copy(src, dst, runs)
        except sqlite3.Error as exc:  # SQLite refused a write (a full disk, a lock held too long, a constraint)
            raise StoreError(f"copying into {destination} failed: {exc}; nothing was written") from exc
        finally:
            if created and sys.exc_info()[0] is not None:
                _remove_store(destination)


def _copy(src: Store, dst: Store, runs: list[Run]) -> list[CopiedRun]:
    run_columns = _columns(src.conn, "runs", ("id",))
    episode_columns = _columns(src.conn, "episodes", ("id", "run_id"))
    step_columns = _columns(src.conn, "steps", ("episode_id",))
    instance_columns = _columns(src.conn, "instances", ())

    def insert(table: str, columns: list[str]) -> str:
        return f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"

    conn = dst.conn
    src.conn.execute("BEGIN")  # one snapshot of the source, even while an evaluation writes into it
    conn.execute("BEGIN IMMEDIATE")
    try:
        copied = []
        for run in runs:
            _refuse_existing(dst, src, run)
            row = src.conn.execute(f"SELECT {', '.join(run_columns)} FROM runs WHERE id = ?", (run.id,)).fetchone()
            run_id = conn.execute(insert("runs", run_columns), row).lastrowid
            assert run_id is not None  # set by every successful INSERT
            instances = [r[0] for r in src.conn.execute(
                "SELECT DISTINCT instance FROM episodes WHERE run_id = ? ORDER BY instance", (run.id,))]
            for name in instances:
                _copy_instance(src, dst, name, instance_columns, insert("instances", instance_columns))
            episodes = src.conn.execute(f"SELECT id, {', '.join(episode_columns)} FROM episodes WHERE run_id = ? "
                                        "ORDER BY id", (run.id,)).fetchall()
            steps = 0
            for old_id, *values in episodes:
                episode_id = conn.execute(insert("episodes", ["run_id", *episode_columns]),
                                          (run_id, *values)).lastrowid
                rows = src.conn.execute(f"SELECT {', '.join(step_columns)} FROM steps WHERE episode_id = ? "
                                        "ORDER BY t", (old_id,)).fetchall()
                conn.executemany(insert("steps", ["episode_id", *step_columns]),
                                 [(episode_id, *r) for r in rows])
                steps += len(rows)
            copied.append(CopiedRun(run.id, run_id, run.key.label, run.key.lookahead, len(episodes), steps,
                                    run.finished is not None))
        broken = conn.execute("PRAGMA foreign_key_check").fetchall()
        if broken:
            raise StoreError(f"the copy into {dst.path} would leave {len(broken)} rows referring to missing ones "
                             f"(first: {broken[0]}); nothing was copied")
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    finally:
        src.conn.execute("ROLLBACK")  # the source is only read
    return copied


def _refuse_existing(dst: Store, src: Store, run: Run) -> None:
    key = run.key
    row = dst.conn.execute("SELECT id FROM runs WHERE agent = ? AND options = ? AND lookahead = ?",
                           (key.agent, key.options, key.lookahead)).fetchone()
    if row is not None:
        name = key.label + (f"@{key.lookahead}" if key.lookahead else "")
        raise StoreError(f"{dst.path} already has a run {name} (run {row[0]}), the name of run {run.id} of "
                         f"{src.path}: a copy never overwrites or merges runs, so nothing was copied; leave that "
                         "run out or copy into another store")


def _copy_instance(src: Store, dst: Store, name: str, columns: list[str], insert: str) -> None:
    """Record instance ``name`` in the destination as the source records it, or check that the destination's record
    has the same fingerprint (a source store from before schema v2 may not record it: nothing to copy)."""
    theirs, ours = src.instance(name), dst.instance(name)
    if theirs is None:
        return
    if ours is None:
        row = src.conn.execute(f"SELECT {', '.join(columns)} FROM instances WHERE name = ?", (name,)).fetchone()
        dst.conn.execute(insert, row)
    elif ours.fingerprint != theirs.fingerprint:
        raise StoreError(f"instance {name} compiles to a different MDP in {src.path} than in {dst.path} "
                         f"(fingerprint {theirs.fingerprint[:12]} vs {ours.fingerprint[:12]}): their episodes "
                         "cannot share one store, so nothing was copied")
