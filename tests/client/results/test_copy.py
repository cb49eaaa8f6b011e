"""``ippc runs copy``: whole runs into another store in one transaction, never overwriting, ids remapped, one schema
version, and the copies replay as the originals do."""

from __future__ import annotations

import sqlite3
from dataclasses import replace
from pathlib import Path

import pytest

from client.commands.cli import main
from client.results import copy as copy_module
from client.results.copy import copy_runs
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import InstanceRef
from client.results.runners import InProcessRunner
from client.results.runs import run_specs
from client.results.store import MIGRATIONS, EpisodeRecord, RunInfo, RunKey, Store, StoreError, migrate
from tests.client.results.eval_fixtures import save_costly


def evaluated(db: Path, mdp: Path, agents: list[str], episodes: int = 3, seed: int = 3) -> None:
    with Store(db) as store:
        jobs, summary = plan_jobs(store, run_specs(agents, []), [InstanceRef(str(mdp))], episodes, seed, "local")
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)


def run_id(db: Path, agent: str) -> int:
    with Store(db, readonly=True) as store:
        return next(r.id for r in store.runs() if r.key.agent == agent)


@pytest.fixture
def source(tmp_path: Path) -> Path:
    """noop and random, 3 episodes each on 'costly'; and host:x, a cut round (5 steps of random's episode 0, as a
    hosted client cut by the time limit would have played them) beside a full one."""
    db = tmp_path / "src" / "src.sqlite"
    db.parent.mkdir()
    evaluated(db, save_costly(tmp_path), ["noop", "random"])
    with Store(db) as store:
        played = next(e for e in store.episodes() if e.index == 0 and store.run(e.run_id).key.agent == "random")
        steps = store.steps(played.id)
        host = store.ensure_run(RunKey("host:x", "{}", 0), RunInfo({"client-name": "x"}, "v", "h", "c", 2, "t"))
        cut = EpisodeRecord(host, played.instance, 0, played.seed, "cut", sum(s.reward for s in steps[:5]), 0.5,
                            tuple(steps[:5]), steps[5].state, "the session time limit ended the round", "v",
                            "time-limit", 5)
        store.write_episode(cut)
        store.write_episode(replace(cut, index=1, status="ok", total=played.total, steps=tuple(steps),
                                    final_state=played.final_state, error=None, cut_reason=None, cut_at=None))
    return db


@pytest.fixture
def destination(tmp_path: Path) -> Path:
    """A store that already holds a run (noop on another MDP), so the copies cannot keep their ids."""
    db = tmp_path / "dst.sqlite"
    evaluated(db, save_costly(tmp_path, name="other"), ["noop"], episodes=2)
    return db


def dump(db: Path) -> list[str]:
    conn = sqlite3.connect(db)
    try:
        return list(conn.iterdump())
    finally:
        conn.close()


def rows(db: Path, run: int) -> tuple[tuple, list[tuple], list[list[tuple]]]:
    """A run's row, its episodes' rows and their steps' rows, all without ids."""
    conn = sqlite3.connect(db)
    try:
        run_row = conn.execute("SELECT * FROM runs WHERE id = ?", (run,)).fetchone()[1:]
        episodes = conn.execute("SELECT * FROM episodes WHERE run_id = ? ORDER BY instance, idx", (run,)).fetchall()
        steps = [conn.execute("SELECT * FROM steps WHERE episode_id = ? ORDER BY t", (e[0],)).fetchall()
                 for e in episodes]
        return run_row, [e[2:] for e in episodes], [[s[1:] for s in episode] for episode in steps]
    finally:
        conn.close()


def test_copied_runs_get_new_ids_keep_every_row_and_replay(source: Path, destination: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    random, host = run_id(source, "random"), run_id(source, "host:x")
    with Store(destination, readonly=True) as store:
        before = [(r.id, r.key.agent) for r in store.runs()]
        old_episode_ids = {e.id for e in store.episodes()}
    assert main(["runs", "copy", "--from", str(source), "--to", str(destination), "--run", str(random),
                 "--run", str(host), "--run", str(random)]) == 0
    out = capsys.readouterr().out
    assert "copied 2 runs (5 episodes, 165 steps)" in out
    copied = {agent: run_id(destination, agent) for agent in ("random", "host:x")}
    line = f"run {random} (random) of {source} -> run {copied['random']} of {destination}: 3 episodes, 120 steps\n"
    assert line in out
    assert f"-> run {copied['host:x']} of {destination}: 2 episodes, 45 steps (the run is not marked finished" in out
    with Store(destination, readonly=True) as store:
        assert [(r.id, r.key.agent) for r in store.runs()] == before + [(2, "random"), (3, "host:x")]
        assert {e.id for e in store.episodes()} & old_episode_ids == old_episode_ids  # the old ones are untouched
        assert {store.instance(n) is not None for n in ("costly", "other")} == {True}
        cut = store.episodes(status="cut")
        assert [(e.run_id, e.cut_reason, e.cut_at, len(store.steps(e.id))) for e in cut] == [(3, "time-limit", 5, 5)]
    for agent, old in (("random", random), ("host:x", host)):
        assert rows(destination, copied[agent]) == rows(source, old)  # identical but for the ids
        assert main(["replay", "--db", str(destination), "--run", str(copied[agent]), "--verify"]) == 0
    assert "3 episodes replay identically" in capsys.readouterr().out


def test_a_run_the_destination_already_names_is_never_overwritten(source: Path, destination: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    before = dump(destination)
    noop, random = run_id(source, "noop"), run_id(source, "random")
    assert main(["runs", "copy", "--from", str(source), "--to", str(destination), "--run", str(random),
                 "--run", str(noop)]) == 2
    err = capsys.readouterr().err
    assert f"already has a run noop (run 1), the name of run {noop} of {source}" in err
    assert "nothing was copied" in err
    assert dump(destination) == before  # not even the random run before it


def test_a_copy_failing_half_way_writes_nothing(source: Path, destination: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A trigger aborts the copy at the third step of the second run, after the first run was written whole."""
    with Store(destination) as store:
        store.conn.execute("CREATE TRIGGER refuse BEFORE INSERT ON steps WHEN NEW.t = 2 AND "
                           "(SELECT COUNT(*) FROM runs) = 3 BEGIN SELECT RAISE(ABORT, 'the disk is full'); END")
    before = dump(destination)
    assert main(["runs", "copy", "--from", str(source), "--to", str(destination), "--run",
                 str(run_id(source, "random")), "--run", str(run_id(source, "host:x"))]) == 2
    assert "the disk is full" in capsys.readouterr().err
    assert dump(destination) == before


def test_a_destination_the_failed_copy_created_is_removed(source: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object) -> None:
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(copy_module, "_copy_instance", broken)
    new = tmp_path / "new.sqlite"
    with pytest.raises(StoreError, match=f"copying into {new} failed: database or disk is full; nothing was written"):
        copy_runs(source, new, [run_id(source, "random")])
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("new")) == []
    monkeypatch.undo()
    assert [c.episodes for c in copy_runs(source, new, [run_id(source, "random")])] == [3]


def test_schema_versions_must_be_this_codes(source: Path, destination: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    old = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(old, isolation_level=None)
    assert migrate(conn, MIGRATIONS[:2]) == 2
    conn.close()
    for args in (["--from", str(old), "--to", str(destination)], ["--from", str(source), "--to", str(old)]):
        before = dump(destination)
        assert main(["runs", "copy", *args, "--run", "1"]) == 2
        assert "schema version 2, this code reads and writes version 3" in capsys.readouterr().err
        assert dump(destination) == before
    conn = sqlite3.connect(old)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2  # the source is never upgraded by a copy
    conn.close()
    assert main(["runs", "--db", str(old)]) == 0  # as the message says: opening it upgrades it
    assert main(["runs", "copy", "--from", str(source), "--to", str(old), "--run", "1"]) == 0
    newer = tmp_path / "newer.sqlite"
    newer.write_bytes(destination.read_bytes())
    conn = sqlite3.connect(newer)
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(StoreError, match="schema version 99, newer than this code's 3"):
        copy_runs(source, newer, [1])


def test_unknown_runs_the_same_store_and_a_different_instance_are_refused(source: Path, destination: Path,
                                                                         tmp_path: Path) -> None:
    new = tmp_path / "new.sqlite"
    with pytest.raises(StoreError, match="has no run 7; runs are 1, 2, 3"):
        copy_runs(source, new, [1, 7])
    assert not new.exists()
    with pytest.raises(StoreError, match="both the source and the destination"):
        copy_runs(source, source.parent / ".." / "src" / source.name, [1])
    other = tmp_path / "other"
    other.mkdir()
    evaluated(destination, save_costly(other, horizon=30), ["noop"])  # another MDP called 'costly'
    before = dump(destination)
    with pytest.raises(StoreError, match="instance costly compiles to a different MDP"):
        copy_runs(source, destination, [run_id(source, "random")])
    assert dump(destination) == before
    with pytest.raises(ValueError, match="at least one --run"):
        copy_runs(source, destination, [])


def test_the_runs_command_says_what_it_needs(source: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["runs"]) == 2
    assert "give --db STORE (or 'ippc runs copy --from SRC --to DST --run ID')" in capsys.readouterr().err
    assert main(["runs", "--db", str(source), "copy", "--from", str(source), "--to", str(tmp_path / "n.sqlite"),
                 "--run", "1"]) == 2
    assert "takes --from SRC and --to DST, not --db" in capsys.readouterr().err
    assert not (tmp_path / "n.sqlite").exists()
