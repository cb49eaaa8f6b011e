"""The SQLite results store: runs, instances, episodes and their steps (standard library ``sqlite3``, WAL mode).

Tables (schema version ``SCHEMA_VERSION``, kept in ``PRAGMA user_version``):

* ``runs``: one row per (agent, canonical options JSON, lookahead); ``lookahead = 0`` means the agent takes no
  lookahead. Reruns of the same configuration attach to the same row (a UNIQUE constraint, not a check). Also the
  fully resolved agent config, code version, machine (hostname, CPU, cores), transport, created/finished times.
* ``instances`` (since v2): per instance name, where it came from (``catalog`` or a ``.npz`` path), its domain,
  horizon, state names and a fingerprint (sha256 of the deterministic ``FactoredMDP.save`` bytes), so replay can tell
  "the instance compiles differently now" apart from "the episode does not replay".
* ``episodes``: UNIQUE (run, instance, index); simulator seed, status, the return, wall time, the final state and
  the code version that produced it. Status ``ok``: a full episode; ``failed``: the agent (or building it) failed,
  ``error`` says how, the steps it completed are kept and it has no return; ``cut`` (since v3): a round of ``ippc
  host`` that an illegal action or the session time limit ended early, as rddlsim ends it: ``cut_reason``
  (``illegal-action`` or ``time-limit``), ``cut_at`` (the step it was cut at, which is the number of steps played:
  steps ``0 .. cut_at - 1`` are stored), ``error`` the details, and its return the sum of the rewards of the steps
  played (IPPC counted such a round with the reward it had). ``ok`` and ``cut`` episodes are results
  (``COUNTED``): the leaderboard counts them, and no evaluation replaces them.
* ``steps``: PRIMARY KEY (episode, t); the pre-decision state s_t (``encode_state``), the flat action index, the
  reward R(s_t, a_t), the decision seconds and the agent's diagnostics JSON.

An episode and all its steps are written in one transaction, so a killed evaluation loses only the episodes in flight.
Migrations: ``MIGRATIONS[v]`` brings a store from version ``v`` to ``v + 1``; opening a store applies the missing
ones in order, each in its own transaction, with foreign-key enforcement off while it runs (a migration may rebuild
a table, as SQLite's documented procedure for schema changes does) and ``PRAGMA foreign_key_check`` before it
commits.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
import urllib.parse
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from planner.errors import IPPCError


class StoreError(IPPCError, ValueError):
    """The results file is not a usable store, or a write contradicts what it holds; the message says why."""


class DuplicateEpisode(StoreError):
    """The store already holds this (run, instance, index) episode (the UNIQUE constraint refused the write)."""


# ------------------------------------------------------------------------------------------------ state text
def encode_state(state: Sequence[int] | np.ndarray) -> str:
    """A compact text form of an integer state ``(n,)``: a digit string when every value is < 10, else JSON."""
    values = [int(v) for v in np.asarray(state).ravel()]
    if all(0 <= v < 10 for v in values):
        return "".join(map(str, values))
    return json.dumps(values, separators=(",", ":"))


def decode_state(text: str) -> np.ndarray:
    """Inverse of ``encode_state``: an int64 array ``(n,)``."""
    if text.startswith("["):
        return np.asarray(json.loads(text), dtype=np.int64)
    return np.frombuffer(text.encode("ascii"), dtype=np.uint8).astype(np.int64) - ord("0")


def now_iso() -> str:
    """The current UTC time, ISO 8601 with seconds."""
    return datetime.now(UTC).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------------------ migrations
def _script(conn: sqlite3.Connection, script: str) -> None:
    """Run ``;``-separated DDL statements inside the caller's transaction (``executescript`` would commit it)."""
    for statement in script.split(";"):
        if statement.strip():
            conn.execute(statement)


def _migrate_to_v1(conn: sqlite3.Connection) -> None:
    _script(conn, """
        CREATE TABLE runs (
            id INTEGER PRIMARY KEY,
            agent TEXT NOT NULL,
            options TEXT NOT NULL,
            lookahead INTEGER NOT NULL,
            config TEXT NOT NULL,
            code_version TEXT NOT NULL,
            hostname TEXT NOT NULL,
            cpu TEXT NOT NULL,
            cores INTEGER NOT NULL,
            transport TEXT NOT NULL,
            created TEXT NOT NULL,
            finished TEXT,
            UNIQUE (agent, options, lookahead)
        );
        CREATE TABLE episodes (
            id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL REFERENCES runs(id),
            instance TEXT NOT NULL,
            idx INTEGER NOT NULL,
            seed INTEGER NOT NULL,
            status TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
            total REAL,
            wall_seconds REAL NOT NULL,
            error TEXT,
            final_state TEXT,
            code_version TEXT NOT NULL,
            finished TEXT NOT NULL,
            UNIQUE (run_id, instance, idx)
        );
        CREATE TABLE steps (
            episode_id INTEGER NOT NULL REFERENCES episodes(id) ON DELETE CASCADE,
            t INTEGER NOT NULL,
            state TEXT NOT NULL,
            action INTEGER NOT NULL,
            reward REAL NOT NULL,
            decision_seconds REAL NOT NULL,
            diagnostics TEXT NOT NULL,
            PRIMARY KEY (episode_id, t)
        ) WITHOUT ROWID;
    """)


def _migrate_to_v2(conn: sqlite3.Connection) -> None:
    _script(conn, """
        CREATE TABLE instances (
            name TEXT PRIMARY KEY,
            source TEXT NOT NULL,
            domain TEXT NOT NULL,
            horizon INTEGER NOT NULL,
            state_names TEXT NOT NULL,
            fingerprint TEXT NOT NULL
        );
        CREATE INDEX episodes_by_instance ON episodes (instance, run_id);
    """)


_EPISODE_COLUMNS = ("id, run_id, instance, idx, seed, status, total, wall_seconds, error, final_state, code_version, "
                    "finished")


def _migrate_to_v3(conn: sqlite3.Connection) -> None:
    """Status ``cut`` with its reason and step: SQLite cannot change a CHECK constraint in place, so the episodes
    table is rebuilt (create, copy every row, drop, rename; foreign keys are off meanwhile, see ``migrate``)."""
    _script(conn, f"""
        CREATE TABLE episodes_v3 (
            id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL REFERENCES runs(id),
            instance TEXT NOT NULL,
            idx INTEGER NOT NULL,
            seed INTEGER NOT NULL,
            status TEXT NOT NULL CHECK (status IN ('ok', 'failed', 'cut')),
            total REAL,
            wall_seconds REAL NOT NULL,
            error TEXT,
            final_state TEXT,
            code_version TEXT NOT NULL,
            finished TEXT NOT NULL,
            cut_reason TEXT CHECK (cut_reason IN ('illegal-action', 'time-limit')),
            cut_at INTEGER CHECK (cut_at >= 0),
            UNIQUE (run_id, instance, idx),
            CHECK ((status = 'cut') = (cut_reason IS NOT NULL)),
            CHECK ((status = 'cut') = (cut_at IS NOT NULL)),
            CHECK (status = 'failed' OR total IS NOT NULL)
        );
        INSERT INTO episodes_v3 ({_EPISODE_COLUMNS}) SELECT {_EPISODE_COLUMNS} FROM episodes;
        DROP TABLE episodes;
        ALTER TABLE episodes_v3 RENAME TO episodes;
        CREATE INDEX episodes_by_instance ON episodes (instance, run_id);
    """)


MIGRATIONS: tuple[Callable[[sqlite3.Connection], None], ...] = (_migrate_to_v1, _migrate_to_v2, _migrate_to_v3)
SCHEMA_VERSION = len(MIGRATIONS)
_TABLES = {"runs", "episodes", "steps", "instances"}
STATUSES = ("ok", "failed", "cut")
COUNTED = ("ok", "cut")  # the statuses of results: counted by the leaderboard, never replaced by an evaluation
CUT_REASONS = ("illegal-action", "time-limit")


def migrate(conn: sqlite3.Connection, migrations: Sequence[Callable[[sqlite3.Connection], None]] = MIGRATIONS,
            path: str = "store") -> int:
    """Apply the missing migrations in order, each in one transaction; returns the resulting version.

    The version is read inside each ``BEGIN IMMEDIATE`` transaction, so two processes opening the same new store
    at once do not both apply a migration: the second waits for the first and then finds nothing left to do.
    Foreign keys are not enforced while migrating (``PRAGMA foreign_keys`` cannot change inside a transaction, and
    dropping a rebuilt table would otherwise delete the rows that refer to it); each migration commits only if
    ``PRAGMA foreign_key_check`` finds nothing, and the connection's setting is restored afterwards.
    """
    enforced = int(conn.execute("PRAGMA foreign_keys").fetchone()[0])
    conn.execute("PRAGMA foreign_keys = OFF")
    try:
        while True:
            conn.execute("BEGIN IMMEDIATE")
            try:
                version = _check_version(conn, len(migrations), path)
                if version == len(migrations):
                    conn.execute("COMMIT")
                    return version
                migrations[version](conn)
                broken = conn.execute("PRAGMA foreign_key_check").fetchall()
                if broken:
                    raise StoreError(f"{path}: migration to schema version {version + 1} would leave {len(broken)} "
                                     f"rows referring to missing ones (first: {broken[0]}); nothing was changed")
                conn.execute(f"PRAGMA user_version = {version + 1}")
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
    finally:
        conn.execute(f"PRAGMA foreign_keys = {'ON' if enforced else 'OFF'}")


def _check_version(conn: sqlite3.Connection, latest: int, path: str) -> int:
    """The schema version of an open store; ``StoreError`` for a newer one or an SQLite file of something else."""
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    if version > latest:
        raise StoreError(f"{path} has schema version {version}, newer than this code's {latest}; "
                         "upgrade ippc-planner to read it")
    if version == 0:
        foreign = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")} - _TABLES
        if foreign:
            raise StoreError(f"{path} is an SQLite file but not an ippc results store "
                             f"(it has tables {', '.join(sorted(foreign))})")
    return version


# ------------------------------------------------------------------------------------------------ records
@dataclass(frozen=True)
class RunKey:
    """What identifies a run: agent name, canonical options JSON (non-default options only) and lookahead (0: none)."""

    agent: str
    options: str
    lookahead: int

    @property
    def label(self) -> str:
        """A short readable name: ``vbp``, ``vbp[damping=0.5]`` (lookahead not included)."""
        opts = json.loads(self.options)
        return self.agent + (f"[{','.join(f'{k}={v}' for k, v in opts.items())}]" if opts else "")


@dataclass(frozen=True)
class RunInfo:
    """Everything stored about a run besides its key."""

    config: dict[str, Any]
    code_version: str
    hostname: str
    cpu: str
    cores: int
    transport: str
    #: what an option missing from an older stored config was: the agent's declared default (by rule, a new option's
    #: default reproduces the behaviour from before it existed), even where today's preset sets another value
    absent: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Run:
    """A stored run row."""

    id: int
    key: RunKey
    config: dict[str, Any]
    code_version: str
    hostname: str
    cpu: str
    cores: int
    transport: str
    created: str
    finished: str | None


@dataclass(frozen=True)
class InstanceRecord:
    """A stored instance: ``source`` is ``catalog`` or the path of a ``.npz`` file."""

    name: str
    source: str
    domain: str
    horizon: int
    state_names: tuple[str, ...]
    fingerprint: str


@dataclass(frozen=True)
class StepRecord:
    """One decision: ``state`` is s_t ``(n,)``, ``action`` the flat index, ``reward`` R(s_t, a_t)."""

    t: int
    state: np.ndarray
    action: int
    reward: float
    decision_seconds: float
    diagnostics: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeRecord:
    """An episode with its steps: ``ok`` (finished), ``failed`` (keeps the steps it completed, no total) or ``cut``
    (a hosted round ended early: ``cut_reason`` in ``CUT_REASONS``, ``cut_at`` = the number of steps played, total =
    the sum of their rewards)."""

    run_id: int
    instance: str
    index: int
    seed: int
    status: str
    total: float | None
    wall_seconds: float
    steps: tuple[StepRecord, ...]
    final_state: np.ndarray | None
    error: str | None = None
    code_version: str = ""
    cut_reason: str | None = None
    cut_at: int | None = None


@dataclass(frozen=True)
class StoredEpisode:
    """An episode row read back (steps are read separately with ``Store.steps``)."""

    id: int
    run_id: int
    instance: str
    index: int
    seed: int
    status: str
    total: float | None
    wall_seconds: float
    error: str | None
    final_state: np.ndarray | None
    code_version: str
    finished: str
    cut_reason: str | None = None
    cut_at: int | None = None


def config_differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """The options, sorted, that both configs name with different values (JSON-normalized values)."""
    return sorted(name for name in set(stored) & set(current) if stored[name] != current[name])


def _json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _check_record(record: EpisodeRecord) -> None:
    """``StoreError`` for a record whose status and fields disagree (before SQLite's CHECK constraints would)."""
    if record.status not in STATUSES:
        raise StoreError(f"episode status must be one of {', '.join(STATUSES)}, got {record.status!r}")
    if record.status == "cut":
        if record.cut_reason not in CUT_REASONS:
            raise StoreError(f"a cut episode needs a reason in {', '.join(CUT_REASONS)}, got {record.cut_reason!r}")
        if record.cut_at != len(record.steps) or record.total is None:
            raise StoreError(f"a cut episode is cut at the number of steps it played ({len(record.steps)}, got "
                             f"{record.cut_at}) and has their total (got {record.total})")
    elif record.cut_reason is not None or record.cut_at is not None:
        raise StoreError(f"only a cut episode has a cut reason and step (status {record.status!r})")


# ------------------------------------------------------------------------------------------------ opening
def _missing(path: Path, create: bool) -> StoreError | None:
    """Why ``path`` cannot be opened as a store before SQLite is asked (None when it may be)."""
    if path.is_dir():
        return StoreError(f"{path} is a directory, not a results store")
    if path.exists():
        return None
    parent = path.parent
    if not parent.is_dir():
        state = "does not exist" if not parent.exists() else "is not a directory"
        return StoreError(f"results store {path}: the directory {parent} {state}")
    if not create:
        return StoreError(f"results store {path} does not exist")
    return None


def _sidecar(path: Path, suffix: str) -> Path:
    """SQLite's ``-wal`` / ``-shm`` file beside ``path``."""
    return path.with_name(path.name + suffix)


def _not_sqlite(path: Path, exc: sqlite3.DatabaseError) -> StoreError:
    return StoreError(f"{path} is not an SQLite results store ({exc})")


def _enter_wal(conn: sqlite3.Connection, timeout: float) -> None:
    """Switch ``conn``'s store to WAL mode. SQLite answers "database is locked" at once, without its busy handler,
    while another connection converts the same new file: retried for up to ``timeout`` seconds (two evaluations
    creating one store at once)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            conn.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _open_writable(path: Path) -> sqlite3.Connection:
    """A read-write connection in WAL mode; ``StoreError`` naming why the store cannot be written."""
    try:
        conn = sqlite3.connect(str(path), timeout=30.0, isolation_level=None)
        _enter_wal(conn, 30.0)
        return conn
    except sqlite3.DatabaseError as exc:
        if not isinstance(exc, sqlite3.OperationalError):
            raise _not_sqlite(path, exc) from None
        if not path.exists():
            raise StoreError(f"cannot create results store {path}: "
                             + ("its directory is read-only" if not os.access(path.parent, os.W_OK) else str(exc))
                             + "; use another --db") from None
        if not os.access(path.parent, os.W_OK):
            reason = (f"its directory {path.parent} is read-only (SQLite keeps {_sidecar(path, '-wal').name} and "
                      f"{_sidecar(path, '-shm').name} beside the store)")
        elif not os.access(path, os.W_OK):
            reason = "the file is read-only"
        else:
            reason = str(exc)
        raise StoreError(f"cannot write to results store {path}: {reason}; copy it to a writable place or use "
                         "another --db") from None


def _open_readonly(path: Path) -> sqlite3.Connection:
    """A connection that never writes: ``mode=ro``, or ``immutable=1`` when SQLite cannot open the store's
    shared-memory file (a read-only directory), unless a write-ahead log holds data that ``immutable`` would skip."""
    if not os.access(path, os.R_OK):
        raise StoreError(f"cannot read results store {path}: permission denied")
    if path.stat().st_size == 0:
        raise StoreError(f"{path} is an empty file, not an ippc results store")
    location = "file:" + urllib.parse.quote(str(path.resolve()))
    try:
        return _probe(sqlite3.connect(location + "?mode=ro", uri=True, timeout=30.0, isolation_level=None))
    except sqlite3.OperationalError as exc:
        if exc.sqlite_errorcode & 0xFF not in (sqlite3.SQLITE_CANTOPEN, sqlite3.SQLITE_READONLY):
            raise StoreError(f"cannot read results store {path}: {exc}") from None
    except sqlite3.DatabaseError as exc:
        raise _not_sqlite(path, exc) from None
    wal = _sidecar(path, "-wal")
    if wal.exists() and wal.stat().st_size > 0:
        raise StoreError(f"cannot read results store {path}: its directory is read-only and {wal.name} holds writes "
                         "not yet checkpointed into the store; copy both files to a writable place")
    try:
        return _probe(sqlite3.connect(location + "?immutable=1", uri=True, isolation_level=None))
    except sqlite3.DatabaseError as exc:
        raise _not_sqlite(path, exc) from None


def _probe(conn: sqlite3.Connection) -> sqlite3.Connection:
    """``conn`` after one read (SQLite opens files lazily: errors surface on the first statement)."""
    try:
        conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
    except BaseException:
        conn.close()
        raise
    return conn


def schema_version(path: str | Path) -> int:
    """The schema version of the store at ``path``, read without upgrading it (opening a ``Store`` would);
    ``StoreError`` when it is missing, not a store, or newer than this code."""
    path = Path(path)
    problem = _missing(path, create=False)
    if problem is not None:
        raise problem
    conn = _open_readonly(path)
    try:
        return _check_version(conn, SCHEMA_VERSION, str(path))
    finally:
        conn.close()


# ------------------------------------------------------------------------------------------------ the store
class Store:
    """An open results store; use as a context manager or call ``close()``. One writer at a time (SQLite locks).

    ``create``: a missing file is created (its directory must exist). ``readonly``: the store is never written: it is
    opened with ``mode=ro``, or with ``immutable=1`` where SQLite cannot create its shared-memory file beside it (a
    published store on read-only media); a store at an older schema version is upgraded first (the one write a
    reader makes), which needs write access.
    """

    def __init__(self, path: str | Path, *, create: bool = True, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        problem = _missing(self.path, create and not readonly)
        if problem is not None:
            raise problem
        if readonly:
            self.conn = _open_readonly(self.path)
            self.version = _check_version(self.conn, SCHEMA_VERSION, str(self.path))
            if self.version == SCHEMA_VERSION:
                self.conn.execute("PRAGMA foreign_keys = ON")
                return
            self.conn.close()
        self.conn = _open_writable(self.path)
        self.conn.execute("PRAGMA synchronous = NORMAL")
        self.conn.execute("PRAGMA foreign_keys = ON")
        self.version = migrate(self.conn, path=str(self.path))
        if readonly:
            self.conn.close()
            self.conn = _open_readonly(self.path)
            self.conn.execute("PRAGMA foreign_keys = ON")

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.conn.close()

    # ------------------------------------------------------------------------------------------- runs
    def ensure_run(self, key: RunKey, info: RunInfo) -> int:
        """The id of the run ``key``, created with ``info`` if it does not exist yet (INSERT OR IGNORE + SELECT).

        An existing run is reused only if its stored config agrees with ``info.config`` on every option (an option
        missing from the older config is taken to be at ``info.absent``, its declared default, which by rule
        reproduces the old behaviour, even where a preset now sets it otherwise); otherwise ``StoreError`` says
        which options differ and how to name the stored configuration.
        """
        self.conn.execute(
            "INSERT OR IGNORE INTO runs (agent, options, lookahead, config, code_version, hostname, cpu, cores, "
            "transport, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (key.agent, key.options, key.lookahead, _json(info.config), info.code_version, info.hostname, info.cpu,
             info.cores, info.transport, now_iso()))
        row = self.conn.execute("SELECT id, config FROM runs WHERE agent = ? AND options = ? AND lookahead = ?",
                                (key.agent, key.options, key.lookahead)).fetchone()
        run_id, stored, current = int(row[0]), json.loads(row[1]), json.loads(_json(info.config))
        absent = json.loads(_json(info.absent))
        stored = {**{name: value for name, value in absent.items() if name in current}, **stored}
        differ = config_differences(stored, current)
        if differ:
            raise StoreError(self._config_conflict(run_id, key, stored, current, differ))
        return run_id

    def _config_conflict(self, run_id: int, key: RunKey, stored: dict[str, Any], current: dict[str, Any],
                         differ: list[str]) -> str:
        """The message for a run whose stored config differs from the current one on the options ``differ``."""
        def values(config: dict[str, Any]) -> str:
            return ", ".join(f"{name}={_json(config[name])}" for name in differ)

        explicit = " ".join(f"--option {key.agent}.{name}={_json(stored[name])}" for name in differ)
        where = key.label + (f", lookahead {key.lookahead}" if key.lookahead else "")
        return (f"run {run_id} of {self.path} ({where}) was played with {values(stored)}, but the same options now "
                f"mean {values(current)} (a default changed), so new episodes cannot join it. Name the stored "
                f"configuration explicitly: run 'ippc runs --db {self.path} --relabel' once (it renames the stored "
                f"runs by today's defaults), then evaluate with {explicit}; or evaluate into another --db")

    def relabel_runs(self, options: dict[int, str]) -> None:
        """Set the stored options JSON of the runs ``{run id: options}`` in one transaction (all or none).

        ``StoreError`` when a new name is already taken by another run (the UNIQUE key would merge two runs).
        """
        conn = self.conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            for run_id in options:  # free the old names first, so that two runs may swap theirs
                conn.execute("UPDATE runs SET options = ? WHERE id = ?", (f"relabel-{run_id}", run_id))
            for run_id, text in options.items():
                conn.execute("UPDATE runs SET options = ? WHERE id = ?", (text, run_id))
            conn.execute("COMMIT")
        except sqlite3.IntegrityError as exc:
            conn.execute("ROLLBACK")
            raise StoreError(f"{self.path}: relabelling would give two runs one name ({exc}); nothing was "
                             "changed") from None
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def mark_run_finished(self, run_id: int) -> None:
        self.conn.execute("UPDATE runs SET finished = ? WHERE id = ?", (now_iso(), run_id))

    def runs(self) -> list[Run]:
        rows = self.conn.execute("SELECT id, agent, options, lookahead, config, code_version, hostname, cpu, cores, "
                                 "transport, created, finished FROM runs ORDER BY id").fetchall()
        return [Run(r[0], RunKey(r[1], r[2], r[3]), json.loads(r[4]), *r[5:]) for r in rows]

    def run(self, run_id: int) -> Run:
        for run in self.runs():
            if run.id == run_id:
                return run
        ids = ", ".join(str(r.id) for r in self.runs()) or "none"
        raise StoreError(f"{self.path} has no run {run_id}; runs are {ids}")

    # -------------------------------------------------------------------------------------- instances
    def ensure_instance(self, record: InstanceRecord) -> None:
        """Record an instance, or check that it compiles to the same MDP as the one already stored."""
        self.conn.execute(
            "INSERT OR IGNORE INTO instances (name, source, domain, horizon, state_names, fingerprint) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (record.name, record.source, record.domain, record.horizon, _json(list(record.state_names)),
             record.fingerprint))
        stored = self.instance(record.name)
        if stored is not None and stored.fingerprint != record.fingerprint:
            raise StoreError(f"instance {record.name} now compiles to a different MDP than the one whose episodes "
                             f"{self.path} holds (fingerprint {record.fingerprint[:12]} vs "
                             f"{stored.fingerprint[:12]}); evaluate into a new --db")

    def instance(self, name: str) -> InstanceRecord | None:
        row = self.conn.execute("SELECT name, source, domain, horizon, state_names, fingerprint FROM instances "
                                "WHERE name = ?", (name,)).fetchone()
        if row is None:
            return None
        return InstanceRecord(row[0], row[1], row[2], int(row[3]), tuple(json.loads(row[4])), row[5])

    # --------------------------------------------------------------------------------------- episodes
    def existing_episodes(self, run_id: int, instance: str) -> dict[int, tuple[int, str]]:
        """``{index: (seed, status)}`` of the stored episodes of one run on one instance."""
        rows = self.conn.execute("SELECT idx, seed, status FROM episodes WHERE run_id = ? AND instance = ?",
                                 (run_id, instance)).fetchall()
        return {int(i): (int(s), st) for i, s, st in rows}

    def write_episode(self, record: EpisodeRecord, *, replace_failed: bool = False) -> int:
        """Insert an episode and its steps in one transaction; returns its id.

        With ``replace_failed`` a stored *failed* episode with the same (run, instance, index) is replaced; a stored
        ``ok`` or ``cut`` episode (a result) is never replaced (the UNIQUE constraint raises ``DuplicateEpisode``).
        """
        _check_record(record)
        conn = self.conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            if replace_failed:
                conn.execute("DELETE FROM episodes WHERE run_id = ? AND instance = ? AND idx = ? AND status = 'failed'",
                             (record.run_id, record.instance, record.index))
            cur = conn.execute(
                "INSERT INTO episodes (run_id, instance, idx, seed, status, total, wall_seconds, error, final_state, "
                "code_version, finished, cut_reason, cut_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (record.run_id, record.instance, record.index, record.seed, record.status, record.total,
                 record.wall_seconds, record.error,
                 None if record.final_state is None else encode_state(record.final_state),
                 record.code_version, now_iso(), record.cut_reason, record.cut_at))
            episode_id = cur.lastrowid
            assert episode_id is not None  # sqlite3 sets it after every successful INSERT
            conn.executemany(
                "INSERT INTO steps (episode_id, t, state, action, reward, decision_seconds, diagnostics) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                [(episode_id, s.t, encode_state(s.state), int(s.action), float(s.reward), float(s.decision_seconds),
                  _json(s.diagnostics)) for s in record.steps])
            conn.execute("COMMIT")
        except sqlite3.IntegrityError as exc:
            conn.execute("ROLLBACK")
            raise DuplicateEpisode(f"episode {record.index} of run {record.run_id} on {record.instance} is already "
                                   f"stored ({exc})") from None
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return episode_id

    def episodes(self, run_id: int | None = None, instance: str | None = None, status: str | None = None,
                 episode_id: int | None = None) -> list[StoredEpisode]:
        """Stored episodes, filtered, ordered by run, instance and index."""
        where: list[str] = []
        args: list[Any] = []
        for column, value in (("run_id", run_id), ("instance", instance), ("status", status), ("id", episode_id)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        sql = (f"SELECT {_EPISODE_COLUMNS}, cut_reason, cut_at FROM episodes"
               + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY run_id, instance, idx")
        return [StoredEpisode(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8],
                              None if r[9] is None else decode_state(r[9]), r[10], r[11], r[12], r[13])
                for r in self.conn.execute(sql, args)]

    def episode(self, episode_id: int) -> StoredEpisode:
        found = self.episodes(episode_id=episode_id)
        if not found:
            raise StoreError(f"{self.path} has no episode {episode_id}")
        return found[0]

    def steps(self, episode_id: int) -> list[StepRecord]:
        rows = self.conn.execute("SELECT t, state, action, reward, decision_seconds, diagnostics FROM steps "
                                 "WHERE episode_id = ? ORDER BY t", (episode_id,)).fetchall()
        return [StepRecord(int(t), decode_state(s), int(a), float(r), float(d), json.loads(g))
                for t, s, a, r, d, g in rows]

    def episode_counts(self) -> dict[int, tuple[int, int, int]]:
        """``{run id: (ok episodes, cut episodes, failed episodes)}`` of the runs that have any."""
        return {int(r): (int(ok), int(cut), int(failed)) for r, ok, cut, failed in self.conn.execute(
            "SELECT run_id, SUM(status = 'ok'), SUM(status = 'cut'), SUM(status = 'failed') FROM episodes "
            "GROUP BY run_id")}

    def episode_hours(self) -> dict[int, float]:
        """``{run id: hours}``: the wall seconds of all its episodes (ok, cut and failed), summed, of the runs that
        have any (what the run cost, one worker's time; on a machine shared with other jobs more than its CPU)."""
        return {int(r): float(seconds) / 3600 for r, seconds in self.conn.execute(
            "SELECT run_id, SUM(wall_seconds) FROM episodes GROUP BY run_id")}

    def failed_counts(self) -> list[tuple[int, str, int]]:
        """``(run_id, instance, number of failed episodes)`` wherever there are some."""
        return [(int(r), i, int(n)) for r, i, n in self.conn.execute(
            "SELECT run_id, instance, COUNT(*) FROM episodes WHERE status = 'failed' GROUP BY run_id, instance "
            "ORDER BY run_id, instance")]

    def cut_counts(self) -> list[tuple[int, str, str, int]]:
        """``(run_id, instance, cut reason, number of cut episodes)`` wherever there are some."""
        return [(int(r), i, why, int(n)) for r, i, why, n in self.conn.execute(
            "SELECT run_id, instance, cut_reason, COUNT(*) FROM episodes WHERE status = 'cut' "
            "GROUP BY run_id, instance, cut_reason ORDER BY run_id, instance, cut_reason")]

    def iter_returns(self) -> Iterator[tuple[int, str, int, float]]:
        """``(run_id, instance, index, return)`` of every counted (``ok`` or ``cut``) episode."""
        yield from self.conn.execute("SELECT run_id, instance, idx, total FROM episodes WHERE status IN ('ok', 'cut') "
                                     "ORDER BY run_id, instance, idx")

    def convergence_counts(self) -> Iterator[tuple[int, str, int, int, int]]:
        """``(run_id, instance, decisions, decisions reporting 'converged', decisions that converged)`` over the
        steps of the counted episodes (``converged`` is null in the diagnostics of agents that do not report it)."""
        yield from self.conn.execute(
            "SELECT e.run_id, e.instance, COUNT(*), COUNT(json_extract(s.diagnostics, '$.converged')), "
            "COALESCE(SUM(json_extract(s.diagnostics, '$.converged') = 1), 0) FROM steps s JOIN episodes e "
            "ON e.id = s.episode_id WHERE e.status IN ('ok', 'cut') GROUP BY e.run_id, e.instance "
            "ORDER BY e.run_id, e.instance")
