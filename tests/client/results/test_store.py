"""The SQLite store: state text, schema migrations, unique runs and episodes, transactional episode writes."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from client.results.store import (
    MIGRATIONS,
    SCHEMA_VERSION,
    DuplicateEpisode,
    EpisodeRecord,
    InstanceRecord,
    RunInfo,
    RunKey,
    StepRecord,
    Store,
    StoreError,
    decode_state,
    encode_state,
    migrate,
)
from tests.client.readonly import read_only_directory

INFO = RunInfo({"seed": 0}, "test", "host", "cpu", 2, "local")


def episode(run_id: int, index: int, status: str = "ok", n_steps: int = 3, seed: int = 11) -> EpisodeRecord:
    steps = tuple(StepRecord(t, np.array([t % 2, 1, 0]), t % 2, float(t), 0.001, {"value": t}) for t in range(n_steps))
    total = float(sum(s.reward for s in steps)) if status == "ok" else None
    return EpisodeRecord(run_id, "inst", index, seed, status, total, 0.01, steps,
                         np.array([1, 1, 0]) if status == "ok" else None, None if status == "ok" else "boom", "v")


@given(st.lists(st.integers(0, 40), max_size=30))
def test_state_text_round_trips(values: list[int]) -> None:
    text = encode_state(values)
    assert decode_state(text).tolist() == values
    if all(v < 10 for v in values):
        assert text == "".join(map(str, values))


def test_new_store_has_current_schema(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        assert store.version == SCHEMA_VERSION == len(MIGRATIONS)
        tables = {r[0] for r in store.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert {"runs", "episodes", "steps", "instances"} <= tables
        assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_v1_store_is_migrated_with_its_data(tmp_path: Path) -> None:
    path = tmp_path / "v1.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    assert migrate(conn, MIGRATIONS[:1]) == 1
    conn.execute("INSERT INTO runs (agent, options, lookahead, config, code_version, hostname, cpu, cores, transport, "
                 "created) VALUES ('noop', '{}', 0, '{}', 'old', 'h', 'c', 1, 'local', 'then')")
    conn.execute("INSERT INTO episodes (run_id, instance, idx, seed, status, total, wall_seconds, final_state, "
                 "code_version, finished) VALUES (1, 'inst', 0, 5, 'ok', 2.5, 0.1, '01', 'old', 'then')")
    conn.execute("INSERT INTO steps VALUES (1, 0, '00', 0, 2.5, 0.01, '{}')")
    conn.close()
    with Store(path) as store:
        assert store.version == SCHEMA_VERSION
        assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        [old] = store.episodes()
        assert (old.instance, old.seed, old.total, old.final_state.tolist()) == ("inst", 5, 2.5, [0, 1])
        assert [s.reward for s in store.steps(old.id)] == [2.5]
        assert store.instance("inst") is None
        store.ensure_instance(InstanceRecord("inst", "catalog", "d", 3, ("a", "b"), "f" * 64))
        assert store.instance("inst").state_names == ("a", "b")


def test_failed_migration_leaves_the_previous_version(tmp_path: Path) -> None:
    def broken(conn: sqlite3.Connection) -> None:
        conn.execute("CREATE TABLE half_done (x)")
        raise RuntimeError("migration bug")

    conn = sqlite3.connect(tmp_path / "m.sqlite", isolation_level=None)
    with pytest.raises(RuntimeError, match="migration bug"):
        migrate(conn, (*MIGRATIONS[:1], broken))
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert conn.execute("SELECT name FROM sqlite_master WHERE name = 'half_done'").fetchone() is None


def test_newer_or_foreign_or_garbage_files_are_refused(tmp_path: Path) -> None:
    newer = tmp_path / "newer.sqlite"
    sqlite3.connect(newer).execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(StoreError, match="newer than this code"):
        Store(newer)
    foreign = tmp_path / "foreign.sqlite"
    sqlite3.connect(foreign).execute("CREATE TABLE customers (name TEXT)")
    with pytest.raises(StoreError, match="not an ippc results store.*customers"):
        Store(foreign)
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"this is not a database at all" * 100)
    for readonly in (False, True):
        with pytest.raises(StoreError, match="not an SQLite results store"):
            Store(garbage, readonly=readonly)
    assert garbage.read_bytes() == b"this is not a database at all" * 100


def test_missing_files_directories_and_empty_files_have_their_own_messages(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=r"^results store \S+missing.sqlite does not exist$"):
        Store(tmp_path / "missing.sqlite", create=False)
    for readonly in (False, True):
        with pytest.raises(StoreError, match=r"results store \S+/no/such/dir/s.sqlite: the directory \S+/no/such/dir "
                                             r"does not exist"):
            Store(tmp_path / "no" / "such" / "dir" / "s.sqlite", readonly=readonly)
    with pytest.raises(StoreError, match=r"is a directory, not a results store"):
        Store(tmp_path)
    (tmp_path / "empty.sqlite").touch()
    with pytest.raises(StoreError, match=r"empty.sqlite is an empty file, not an ippc results store"):
        Store(tmp_path / "empty.sqlite", readonly=True)
    assert not (tmp_path / "missing.sqlite").exists() and (tmp_path / "empty.sqlite").stat().st_size == 0


class _BarrierConnection(sqlite3.Connection):
    """Holds its first ``BEGIN IMMEDIATE`` until every connection of the test has reached its own: the interleaving
    in which two openings of one new store both find it empty, if the version is read outside the transaction."""

    barrier: threading.Barrier

    def execute(self, sql: str, *args: object) -> sqlite3.Cursor:  # type: ignore[override]
        if sql == "BEGIN IMMEDIATE" and not getattr(self, "passed", False):
            self.passed = True
            self.barrier.wait(timeout=30)
        return super().execute(sql, *args)


class _LockedOnceConnection(sqlite3.Connection):
    """Answers the first switch to WAL mode with "database is locked", as SQLite does at once (no busy handler)
    while another connection converts the same new file."""

    refused = 0

    def execute(self, sql: str, *args: object) -> sqlite3.Cursor:  # type: ignore[override]
        if sql == "PRAGMA journal_mode = WAL" and not _LockedOnceConnection.refused:
            _LockedOnceConnection.refused += 1
            raise sqlite3.OperationalError("database is locked")
        return super().execute(sql, *args)


def test_a_store_being_converted_to_wal_by_another_opening_is_waited_for(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    connect = sqlite3.connect
    monkeypatch.setattr(sqlite3, "connect", lambda *a, **k: connect(*a, **k, factory=_LockedOnceConnection))
    with Store(tmp_path / "new.sqlite") as store:
        run = store.ensure_run(RunKey("noop", "{}", 0), INFO)
        store.write_episode(episode(run, 0))
    assert _LockedOnceConnection.refused == 1
    monkeypatch.undo()
    with Store(tmp_path / "new.sqlite", readonly=True) as store:
        assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_concurrent_openings_of_a_new_store_do_not_race(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two evaluations creating one store at once: each migration reads the version inside its transaction, so the
    second opening finds the schema done (before: ``table runs already exists``)."""
    openers = 3
    _BarrierConnection.barrier = threading.Barrier(openers)
    connect = sqlite3.connect
    monkeypatch.setattr(sqlite3, "connect", lambda *a, **k: connect(*a, **k, factory=_BarrierConnection))
    path = tmp_path / "new.sqlite"
    errors: list[BaseException] = []
    run_ids: list[int] = []

    def open_and_write(k: int) -> None:
        try:
            with Store(path) as store:
                run_ids.append(store.ensure_run(RunKey("noop", "{}", 0), INFO))
                store.write_episode(episode(run_ids[-1], k))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_and_write, args=(k,)) for k in range(openers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert errors == [] and len(set(run_ids)) == 1
    monkeypatch.undo()
    with Store(path, readonly=True) as store:
        assert store.version == SCHEMA_VERSION and sorted(e.index for e in store.episodes()) == list(range(openers))


def test_read_only_opens_never_write_and_see_only_committed_data(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    with Store(path) as writer:
        run = writer.ensure_run(RunKey("noop", "{}", 0), INFO)
        writer.write_episode(episode(run, 0))
        writer.conn.execute("BEGIN IMMEDIATE")  # a writer in the middle of a transaction
        writer.conn.execute("UPDATE runs SET transport = 'changing' WHERE id = ?", (run,))
        with Store(path, readonly=True) as reader:
            assert [r.transport for r in reader.runs()] == ["local"] and len(reader.episodes()) == 1
            with pytest.raises(sqlite3.OperationalError, match="readonly"):
                reader.conn.execute("DELETE FROM episodes")
        writer.conn.execute("ROLLBACK")


def test_a_store_on_read_only_media_is_read_but_not_written(tmp_path: Path) -> None:
    source = tmp_path / "published"
    source.mkdir()
    with Store(source / "results.sqlite") as store:
        run = store.ensure_run(RunKey("noop", "{}", 0), INFO)
        store.write_episode(episode(run, 0))
    with read_only_directory(source, tmp_path / "media") as media:
        store_path = media / "results.sqlite"
        assert not (media / "results.sqlite-shm").exists()  # nothing for mode=ro to read: immutable=1 is used
        with Store(store_path, readonly=True) as store:
            assert [e.total for e in store.episodes()] == [3.0] and store.version == SCHEMA_VERSION
        with pytest.raises(StoreError, match=r"cannot write to results store \S+results.sqlite: its directory \S+ is "
                                             r"read-only \(SQLite keeps results.sqlite-wal and results.sqlite-shm"):
            Store(store_path)
        with pytest.raises(StoreError, match=r"cannot create results store \S+other.sqlite: its directory is "
                                             r"read-only; use another --db"):
            Store(media / "other.sqlite")


def test_an_old_store_opened_read_only_is_upgraded_first(tmp_path: Path) -> None:
    path = tmp_path / "v1.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    migrate(conn, MIGRATIONS[:1])
    conn.close()
    with Store(path, readonly=True) as store:
        assert store.version == SCHEMA_VERSION and store.instance("x") is None


def test_runs_are_identified_by_agent_options_and_lookahead(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        a = store.ensure_run(RunKey("vbp", "{}", 4), INFO)
        assert store.ensure_run(RunKey("vbp", "{}", 4), RunInfo({}, "other", "h2", "c2", 8, "x")) == a
        others = {store.ensure_run(RunKey("vbp", "{}", 9), INFO), store.ensure_run(RunKey("vbp", '{"a":1}', 4), INFO),
                  store.ensure_run(RunKey("noop", "{}", 0), INFO)}
        assert len(others | {a}) == 4
        assert store.run(a).code_version == "test"  # the first creation's info is kept
        with pytest.raises(StoreError, match="no run 99; runs are 1, 2, 3, 4"):
            store.run(99)


def test_a_run_is_continued_only_under_the_config_it_was_played_with(tmp_path: Path) -> None:
    """The seam for changes of defaults: the same key with another resolved config refuses to attach episodes."""
    stored = {"seed": 0, "lookahead": 4, "iterations": 40, "damping": 0.5}
    with Store(tmp_path / "s.sqlite") as store:
        run = store.ensure_run(RunKey("vbp", "{}", 4), RunInfo(stored, "old", "h", "c", 1, "local"))
        # a new option an old config does not name is at its default, which reproduces the old behaviour
        assert store.ensure_run(RunKey("vbp", "{}", 4), RunInfo({**stored, "schedule": "flood"}, "new", "h", "c", 1,
                                                                 "local")) == run
        changed = {**stored, "iterations": 100, "damping": 0.7}
        with pytest.raises(StoreError) as caught:
            store.ensure_run(RunKey("vbp", "{}", 4), RunInfo(changed, "new", "h", "c", 1, "local"))
        message = str(caught.value)
        assert f"run {run} of {store.path} (vbp, lookahead 4) was played with damping=0.5, iterations=40, but the " \
               "same options now mean damping=0.7, iterations=100 (a default changed)" in message
        assert f"run 'ippc runs --db {store.path} --relabel' once" in message
        assert "--option vbp.damping=0.5 --option vbp.iterations=40; or evaluate into another --db" in message
        assert len(store.runs()) == 1 and store.run(run).config == stored


def test_relabelling_runs_is_atomic(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        a = store.ensure_run(RunKey("vbp", "{}", 4), INFO)
        b = store.ensure_run(RunKey("vbp", '{"damping":0.5}', 4), INFO)
        c = store.ensure_run(RunKey("vbp", '{"tol":1}', 4), INFO)
        store.relabel_runs({a: '{"damping":0.5}', b: "{}"})  # two runs may swap their names
        assert {r.id: r.key.options for r in store.runs()} == {a: '{"damping":0.5}', b: "{}", c: '{"tol":1}'}
        with pytest.raises(StoreError, match="would give two runs one name.*nothing was changed"):
            store.relabel_runs({a: '{"x":1}', c: "{}"})
        assert {r.id: r.key.options for r in store.runs()} == {a: '{"damping":0.5}', b: "{}", c: '{"tol":1}'}


def test_episodes_are_unique_and_written_atomically(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        run = store.ensure_run(RunKey("noop", "{}", 0), INFO)
        first = store.write_episode(episode(run, 0))
        with pytest.raises(StoreError, match="already stored"):
            store.write_episode(episode(run, 0))
        with pytest.raises(StoreError, match="already stored"):
            store.write_episode(episode(run, 0), replace_failed=True)  # an ok episode is never replaced
        broken = episode(run, 1)
        broken = EpisodeRecord(**{**broken.__dict__, "steps": broken.steps + (broken.steps[0],)})  # duplicate t=0
        with pytest.raises(StoreError):
            store.write_episode(broken)
        assert [e.index for e in store.episodes()] == [0]
        assert store.conn.execute("SELECT COUNT(*) FROM steps").fetchone()[0] == 3
        stored = store.steps(first)
        assert [s.state.tolist() for s in stored] == [[0, 1, 0], [1, 1, 0], [0, 1, 0]]
        assert stored[2].diagnostics == {"value": 2}


def test_failed_episode_is_replaced_only_on_request(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        run = store.ensure_run(RunKey("noop", "{}", 0), INFO)
        store.write_episode(episode(run, 0, "failed", n_steps=2))
        assert store.existing_episodes(run, "inst") == {0: (11, "failed")}
        with pytest.raises(StoreError, match="already stored"):
            store.write_episode(episode(run, 0))
        store.write_episode(episode(run, 0), replace_failed=True)
        [e] = store.episodes()
        assert (e.status, e.error, len(store.steps(e.id))) == ("ok", None, 3)
        assert store.conn.execute("SELECT COUNT(*) FROM steps").fetchone()[0] == 3  # the failed steps went too


def test_instance_fingerprint_must_not_change(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        record = InstanceRecord("inst", "catalog", "d", 40, ("a",), "a" * 64)
        store.ensure_instance(record)
        store.ensure_instance(record)
        with pytest.raises(StoreError, match="compiles to a different MDP"):
            store.ensure_instance(InstanceRecord("inst", "catalog", "d", 40, ("a",), "b" * 64))


def cut_episode(run_id: int, index: int, n_steps: int = 2, reason: str = "illegal-action") -> EpisodeRecord:
    played = episode(run_id, index, n_steps=n_steps)
    return EpisodeRecord(**{**played.__dict__, "status": "cut", "error": "illegal action at step 2",
                            "cut_reason": reason, "cut_at": n_steps})


def _rows(conn: sqlite3.Connection, table: str, columns: str = "*") -> list[tuple]:
    return conn.execute(f"SELECT {columns} FROM {table} ORDER BY 1, 2").fetchall()


def test_v2_store_is_migrated_to_v3_keeping_every_row(tmp_path: Path) -> None:
    """v3 rebuilds the episodes table (a CHECK constraint cannot change in place): every run, instance, episode and
    step is still there, unchanged, the steps still refer to their episodes, and foreign keys are enforced again."""
    path = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    assert migrate(conn, MIGRATIONS[:2]) == 2
    conn.execute("PRAGMA foreign_keys = ON")
    for agent in ("noop", "vbp"):
        conn.execute("INSERT INTO runs (agent, options, lookahead, config, code_version, hostname, cpu, cores, "
                     "transport, created) VALUES (?, '{}', 4, '{\"seed\":0}', 'old', 'h', 'c', 2, 'local', 'then')",
                     (agent,))
    conn.execute("INSERT INTO instances VALUES ('inst', 'catalog', 'd', 3, '[\"a\",\"b\"]', ?)", ("f" * 64,))
    for k, (run, status) in enumerate([(1, "ok"), (1, "failed"), (2, "ok")]):
        conn.execute("INSERT INTO episodes (run_id, instance, idx, seed, status, total, wall_seconds, error, "
                     "final_state, code_version, finished) VALUES (?, 'inst', ?, ?, ?, ?, 0.5, ?, ?, 'old', 'then')",
                     (run, k, 100 + k, status, None if status == "failed" else 1.5 * k,
                      "boom" if status == "failed" else None, None if status == "failed" else "01"))
        for t in range(3 - (status == "failed")):
            conn.execute("INSERT INTO steps VALUES (?, ?, '10', ?, ?, 0.01, ?)", (k + 1, t, t, 0.5 * t, f'{{"t":{t}}}'))
    before = {table: _rows(conn, table) for table in ("runs", "instances", "episodes", "steps")}
    conn.close()
    with Store(path, readonly=True) as store:  # a reader upgrades an older store first
        assert store.version == SCHEMA_VERSION == 3
        after = {table: _rows(store.conn, table) for table in ("runs", "instances", "steps")}
        episodes = _rows(store.conn, "episodes", "*")
        assert after == {t: before[t] for t in after}
        assert [row[:12] for row in episodes] == before["episodes"] and all(row[12:] == (None, None)
                                                                             for row in episodes)
        assert store.conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert [len(store.steps(e.id)) for e in store.episodes()] == [3, 2, 3]
    with Store(path) as store:
        assert store.conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        with pytest.raises(sqlite3.IntegrityError):  # the steps' foreign key points at the rebuilt table
            store.conn.execute("INSERT INTO steps VALUES (99, 0, '00', 0, 0.0, 0.0, '{}')")
        store.write_episode(episode(1, 1), replace_failed=True)  # ON DELETE CASCADE still removes its steps
        assert store.conn.execute("SELECT COUNT(*) FROM steps").fetchone()[0] == 9
        store.write_episode(cut_episode(2, 5))
        with pytest.raises(sqlite3.IntegrityError, match="CHECK"):
            store.conn.execute("UPDATE episodes SET status = 'bogus' WHERE idx = 5")
        with pytest.raises(sqlite3.IntegrityError, match="CHECK"):
            store.conn.execute("UPDATE episodes SET cut_reason = NULL WHERE idx = 5")


def test_a_cut_episode_is_a_result_with_its_reason_and_step(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        run = store.ensure_run(RunKey("host:x", "{}", 0), INFO)
        store.write_episode(cut_episode(run, 0, n_steps=2, reason="time-limit"))
        [e] = store.episodes()
        assert (e.status, e.total, e.cut_reason, e.cut_at, len(store.steps(e.id))) == ("cut", 1.0, "time-limit", 2, 2)
        assert store.existing_episodes(run, "inst") == {0: (11, "cut")}
        assert store.episode_counts() == {run: (0, 1, 0)} and store.cut_counts() == [(run, "inst", "time-limit", 1)]
        assert list(store.iter_returns()) == [(run, "inst", 0, 1.0)]
        with pytest.raises(DuplicateEpisode):  # never replaced, not even when failed episodes are
            store.write_episode(episode(run, 0), replace_failed=True)
        assert store.episodes()[0].status == "cut"
        for bad, message in ((dict(cut_at=5), "cut at the number of steps it played"),
                             (dict(cut_reason="tired"), "needs a reason in illegal-action, time-limit"),
                             (dict(total=None), "has their total"),
                             (dict(status="ok"), "only a cut episode has a cut reason"),
                             (dict(status="lost"), "status must be one of ok, failed, cut")):
            with pytest.raises(StoreError, match=message):
                store.write_episode(EpisodeRecord(**{**cut_episode(run, 1).__dict__, **bad}))
        assert len(store.episodes()) == 1


def test_an_option_an_old_config_lacks_is_compared_at_its_declared_default(tmp_path: Path) -> None:
    """A preset may set a new option away from its default: the old run (which lacks the option, so played at the
    default) must not take episodes of today's preset."""
    stored = {"seed": 0, "preset": "competition", "seconds": 0.9}
    with Store(tmp_path / "s.sqlite") as store:
        run = store.ensure_run(RunKey("thts", '{"preset":"competition"}', 0), RunInfo(stored, "old", "h", "c", 1, "l"))
        today = {**stored, "common_draws": True}
        with pytest.raises(StoreError, match="was played with common_draws=false, but the same options now mean "
                                             "common_draws=true"):
            store.ensure_run(RunKey("thts", '{"preset":"competition"}', 0),
                             RunInfo(today, "new", "h", "c", 1, "l", absent={"common_draws": False}))
        assert store.ensure_run(RunKey("thts", '{"preset":"competition"}', 0),
                                RunInfo(today, "new", "h", "c", 1, "l", absent={"common_draws": True})) == run
        assert store.run(run).config == stored


def test_episode_hours_sum_every_episodes_wall_seconds(tmp_path: Path) -> None:
    with Store(tmp_path / "h.sqlite") as store:
        run = store.ensure_run(RunKey("a", "{}", 0), RunInfo({}, "v", "h", "c", 1, "local"))
        other = store.ensure_run(RunKey("b", "{}", 0), RunInfo({}, "v", "h", "c", 1, "local"))
        store.write_episode(EpisodeRecord(run, "i", 0, 1, "ok", 1.0, 1800.0, (), None))
        store.write_episode(EpisodeRecord(run, "j", 0, 2, "failed", None, 5400.0, (), None, "boom"))
        store.write_episode(EpisodeRecord(other, "i", 0, 1, "ok", 1.0, 36.0, (), None))
        assert store.episode_hours() == {run: pytest.approx(2.0), other: pytest.approx(0.01)}
