"""Evaluations: common random numbers, failed episodes, resuming, runners, and a SIGKILL mid-run."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from client.commands.cli import main
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import InstanceRef
from client.results.runners import InProcessRunner, ProcessPoolRunner, play_local_job
from client.results.runs import episode_seed, parse_agent_options, run_specs
from client.results.store import EpisodeRecord, Store
from planner.agents import build_agent
from planner.simulator import run_episode
from tests.client.results.eval_fixtures import TEST_AGENTS, costly_mdp, save_costly

ROOT = Path(__file__).resolve().parents[3]


def run_eval(store: Store, agent_names: list[str], refs: list[InstanceRef], episodes: int, *, seed: int = 0,
             lookaheads: tuple[int, ...] = (4, 9), workers: int = 1, retry: bool = False,
             options: list[str] = ()) -> tuple[int, int, int]:
    specs = run_specs(agent_names, lookaheads, parse_agent_options(options, agent_names))
    runner = InProcessRunner("test") if workers == 1 else ProcessPoolRunner("test", workers)
    jobs, summary = plan_jobs(store, specs, refs, episodes, seed, runner.transport, retry)
    evaluate(store, runner, jobs, summary, retry, progress=False)
    return summary.planned, summary.skipped, summary.played


# --------------------------------------------------------------------------------------------- episodes
def test_a_stored_episode_is_the_simulator_episode(tmp_path: Path) -> None:
    """The runner's loop plays exactly planner.simulator.run_episode (same seed for simulator and agent)."""
    path = save_costly(tmp_path)
    with Store(tmp_path / "r.sqlite") as store:
        run_eval(store, ["random"], [InstanceRef(str(path))], 3, seed=7)
        mdp = costly_mdp()
        for stored in store.episodes():
            reference = run_episode(mdp, build_agent("random", mdp), stored.seed)
            steps = store.steps(stored.id)
            assert [s.action for s in steps] == reference.actions.tolist()
            assert [s.reward for s in steps] == reference.rewards.tolist()
            assert np.array_equal(np.array([s.state for s in steps] + [stored.final_state]), reference.states)
            assert stored.total == reference.total


def test_common_random_numbers_across_agents(tmp_path: Path, test_agents: None) -> None:
    a, b = save_costly(tmp_path, name="first"), save_costly(tmp_path, name="second")
    with Store(tmp_path / "r.sqlite") as store:
        run_eval(store, ["noop", "random", "test_lookahead"], [InstanceRef(str(a)), InstanceRef(str(b))], 4)
        seeds: dict[tuple[str, int], set[int]] = {}
        for e in store.episodes():
            seeds.setdefault((e.instance, e.index), set()).add(e.seed)
        assert len(seeds) == 8 and all(len(s) == 1 for s in seeds.values())  # one seed per (instance, e), 4 runs
        assert len({s for group in seeds.values() for s in group}) == 8
        assert seeds["first", 2] == {episode_seed(0, "first", 2)}
        lookahead_runs = [r for r in store.runs() if r.key.agent == "test_lookahead"]
        assert sorted(r.key.lookahead for r in lookahead_runs) == [4, 9]
        returns = {r.key.lookahead: [e.total for e in store.episodes(run_id=r.id)] for r in lookahead_runs}
        assert returns[4] != returns[9]  # the lookahead reached the agent


def test_a_raising_agent_is_stored_as_failed_and_the_evaluation_goes_on(tmp_path: Path, test_agents: None) -> None:
    path = save_costly(tmp_path)
    with Store(tmp_path / "r.sqlite") as store:
        run_eval(store, ["test_failing"], [InstanceRef(str(path))], 8, options=["test_failing.fail_at=3"])
        episodes = store.episodes()
        assert len(episodes) == 8
        failed = [e for e in episodes if e.status == "failed"]
        assert failed and {e.seed % 2 for e in failed} == {1}
        assert all(e.status == "ok" for e in episodes if e.seed % 2 == 0)
        for e in failed:
            assert e.total is None and e.error == "step 3: RuntimeError: planner exploded on purpose"
            assert [s.t for s in store.steps(e.id)] == [0, 1, 2]
        # rerunning skips them; --retry-failed plays them again (same failure, replaced, still unique)
        assert run_eval(store, ["test_failing"], [InstanceRef(str(path))], 8,
                        options=["test_failing.fail_at=3"])[2] == 0
        assert run_eval(store, ["test_failing"], [InstanceRef(str(path))], 8, retry=True,
                        options=["test_failing.fail_at=3"])[2] == len(failed)
        assert len(store.episodes()) == 8


def test_resuming_never_plays_a_cut_episode_again(tmp_path: Path) -> None:
    """A cut round (ippc host) is a result, not a failure: neither a rerun nor --retry-failed replaces it."""
    ref = InstanceRef(str(save_costly(tmp_path)))
    with Store(tmp_path / "r.sqlite") as store:
        run_eval(store, ["noop"], [ref], 1)
        [first] = store.episodes()
        played = store.steps(first.id)[:2]
        store.write_episode(EpisodeRecord(first.run_id, "costly", 1, episode_seed(0, "costly", 1), "cut", 1.25, 0.0,
                                          tuple(played), None, "cut on purpose", "test", "time-limit", 2))
        cut_id = store.episodes(status="cut")[0].id
        assert run_eval(store, ["noop"], [ref], 3, retry=True) == (3, 2, 1)
        assert [(e.index, e.status) for e in store.episodes()] == [(0, "ok"), (1, "cut"), (2, "ok")]
        assert store.episodes(status="cut")[0].id == cut_id


def test_an_agent_refusing_the_instance_fails_its_episodes_only(tmp_path: Path, test_agents: None) -> None:
    ref = InstanceRef(str(save_costly(tmp_path)))
    with Store(tmp_path / "r.sqlite") as store:
        run_eval(store, ["test_refusing", "noop"], [ref], 3)
        by_agent = {r.key.agent: store.episodes(run_id=r.id) for r in store.runs()}
        assert [e.status for e in by_agent["noop"]] == ["ok"] * 3
        assert {(e.status, e.error) for e in by_agent["test_refusing"]} == {
            ("failed", "building the agent: ValueError: costly is too large for me")}


def test_rerun_resumes_and_a_different_base_seed_is_refused(tmp_path: Path) -> None:
    ref = InstanceRef(str(save_costly(tmp_path)))
    with Store(tmp_path / "r.sqlite") as store:
        assert run_eval(store, ["noop", "random"], [ref], 3) == (6, 0, 6)
        before = {(e.run_id, e.index): (e.id, e.total) for e in store.episodes()}
        assert run_eval(store, ["noop", "random"], [ref], 5) == (10, 6, 4)
        after = {(e.run_id, e.index): (e.id, e.total) for e in store.episodes()}
        assert len(after) == 10 and all(after[k] == v for k, v in before.items())
        with pytest.raises(ValueError, match="holds episode 0 of noop on costly with seed .* base seed"):
            run_eval(store, ["noop"], [ref], 3, seed=1)


def test_an_episode_stored_meanwhile_by_another_evaluation_is_kept(tmp_path: Path) -> None:
    ref = InstanceRef(str(save_costly(tmp_path)))
    with Store(tmp_path / "r.sqlite") as store:
        jobs, summary = plan_jobs(store, run_specs(["noop"], []), [ref], 3, 0, "local")
        intruder = play_local_job(jobs[1], "other evaluation")
        store.write_episode(intruder)  # as a concurrent evaluation of the same run would
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)
        assert (summary.played, summary.duplicates) == (2, 1)
        assert [e.code_version for e in store.episodes()] == ["test", "other evaluation", "test"]


def test_process_pool_gives_the_in_process_results(tmp_path: Path) -> None:
    ref = InstanceRef(str(save_costly(tmp_path)))
    results = []
    for workers in (1, 2):
        with Store(tmp_path / f"w{workers}.sqlite") as store:
            run_eval(store, ["random"], [ref], 6, workers=workers)
            results.append({(e.index, e.seed, e.total) for e in store.episodes()})
    assert results[0] == results[1]


def test_play_local_job_builds_a_fresh_agent(tmp_path: Path) -> None:
    """Episode results do not depend on which episodes a worker played before."""
    ref = InstanceRef(str(save_costly(tmp_path)))
    with Store(tmp_path / "r.sqlite") as store:
        jobs, _ = plan_jobs(store, run_specs(["random"], []), [ref], 3, 0, "local")
    forward = [play_local_job(j, "v").total for j in jobs]
    backward = [play_local_job(j, "v").total for j in reversed(jobs)]
    assert forward == backward[::-1]


# --------------------------------------------------------------------------------------------- command line
def count(db: Path) -> tuple[int, int, int]:
    conn = sqlite3.connect(db)
    try:
        total = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
        distinct = conn.execute("SELECT COUNT(*) FROM (SELECT DISTINCT run_id, instance, idx "
                                "FROM episodes)").fetchone()[0]
        partial = conn.execute("SELECT COUNT(*) FROM episodes e WHERE status = 'ok' AND "
                               "(SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id) != 40").fetchone()[0]
        return total, distinct, partial
    except sqlite3.OperationalError:  # not created yet
        return 0, 0, 0
    finally:
        conn.close()


def child_pids(pid: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for its reaper counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from /proc (Linux)")
@pytest.mark.parametrize("workers", [1, 2])
def test_sigkill_mid_evaluation_then_rerun_stores_every_episode_once(tmp_path: Path, workers: int) -> None:
    path = save_costly(tmp_path)
    db = tmp_path / "killed.sqlite"
    episodes = 200
    command = [sys.executable, "-m", "client", "evaluate", "--agents", "noop,random", "--instances", str(path),
               "--episodes", str(episodes), "--db", str(db), "--local", "--workers", str(workers), "--no-progress"]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while count(db)[0] < 20 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, f"the evaluation ended before it could be killed: {proc.stderr.read()}"
        children = child_pids(proc.pid)
        assert len(children) >= workers - 1  # the pool workers (and multiprocessing's resource tracker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    orphans = [pid for pid in children if alive(pid)]
    for pid in orphans:
        os.kill(pid, signal.SIGKILL)
    assert not orphans, "pool workers outlived the killed evaluation"
    stored, distinct, partial = count(db)
    assert 20 <= stored < 2 * episodes and stored == distinct and partial == 0
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{stored} already stored, {2 * episodes - stored} to play" in done.stderr
    assert count(db) == (2 * episodes, 2 * episodes, 0)


def test_cli_evaluate_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = str(tmp_path / "r.sqlite")
    assert main(["evaluate", "--agents", "noop", "--instances", "nowhere", "--db", db, "--local"]) == 2
    assert "unknown domain or instance in 'nowhere'" in capsys.readouterr().err
    assert main(["evaluate", "--agents", "nobody", "--instances", "sysadmin:1", "--db", db, "--local"]) == 2
    assert "unknown agent 'nobody'" in capsys.readouterr().err
    path = str(save_costly(tmp_path))
    assert main(["evaluate", "--agents", "noop", "--instances", path, "--db", db, "--local", "--episodes", "0"]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------- planner daemons
def episodes_of(db: Path) -> list[tuple]:
    conn = sqlite3.connect(db)
    rows = conn.execute("SELECT r.agent, e.instance, e.idx, e.seed, e.status, e.total FROM episodes e "
                        "JOIN runs r ON r.id = e.run_id ORDER BY 1, 2, 3").fetchall()
    actions = conn.execute("SELECT r.agent, e.idx, s.t, s.action FROM steps s JOIN episodes e ON e.id = s.episode_id "
                           "JOIN runs r ON r.id = e.run_id ORDER BY 1, 2, 3").fetchall()
    conn.close()
    return rows + actions


def test_episodes_through_a_daemon_equal_the_in_process_ones(tmp_path: Path) -> None:
    """The default path starts a daemon, sends every decision over Zenoh, and stores exactly the --local episodes."""
    path = str(save_costly(tmp_path))
    common = ["evaluate", "--agents", "noop,random", "--instances", path, "--episodes", "4", "--no-progress"]
    assert main([*common, "--db", str(tmp_path / "daemon.sqlite"), "--workers", "2"]) == 0
    assert main([*common, "--db", str(tmp_path / "local.sqlite"), "--local"]) == 0
    through_daemon = episodes_of(tmp_path / "daemon.sqlite")
    assert len(through_daemon) == 8 + 8 * 40 and through_daemon == episodes_of(tmp_path / "local.sqlite")
    with Store(tmp_path / "daemon.sqlite") as store:
        assert {r.transport for r in store.runs()} == {"zenoh (daemon started for the evaluation)"}
        run_ids = [r.id for r in store.runs()]
    for run_id in run_ids:  # the episodes played through the daemon replay exactly
        assert main(["replay", "--db", str(tmp_path / "daemon.sqlite"), "--run", str(run_id), "--verify"]) == 0


def test_no_daemon_behind_the_endpoint_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tests.server.helpers import free_port

    path = str(save_costly(tmp_path))
    start = time.monotonic()
    assert main(["evaluate", "--agents", "noop", "--instances", path, "--db", str(tmp_path / "r.sqlite"),
                 "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--timeout", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "cannot connect to a planner daemon or router" in err and time.monotonic() - start < 60


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="the daemon's parent-death signal is Linux only")
def test_sigkill_of_a_daemon_evaluation_leaves_no_daemon_and_resumes(tmp_path: Path) -> None:
    path = save_costly(tmp_path)
    db = tmp_path / "killed.sqlite"
    command = [sys.executable, "-m", "client", "evaluate", "--agents", "random", "--instances", str(path),
               "--episodes", "100", "--db", str(db), "--no-progress"]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while count(db)[0] < 5 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the evaluation ended before it could be killed"
        daemons = child_pids(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in daemons) and time.monotonic() < deadline:
        time.sleep(0.1)
    leftover = [pid for pid in daemons if alive(pid)]
    for pid in leftover:
        os.kill(pid, signal.SIGKILL)
    assert daemons and not leftover, "the evaluation's daemon outlived it"
    stored = count(db)[0]
    assert stored < 100
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert count(db) == (100, 100, 0)


def test_running_daemons_are_discovered_and_a_planner_failure_is_a_failed_episode(
        tmp_path: Path, test_agents: None, capsys: pytest.CaptureFixture[str]) -> None:
    """--endpoint: a daemon started elsewhere; its planner raising (the daemon answers a failed decision, never a
    noop) fails the episode."""
    from tests.server.helpers import free_port, start_daemon, write_config

    path = str(save_costly(tmp_path))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = write_config(tmp_path / "daemon.json5", {"plugins": {"ippc": {"agents": TEST_AGENTS}}})
    db = str(tmp_path / "r.sqlite")
    with start_daemon(tmp_path, "--listen", endpoint, "--config", str(config), "--mdp", path,
                      "--planner-id", "far-away"):
        code = main(["evaluate", "--agents", "test_failing,random", "--instances", path, "--episodes", "4",
                     "--option", "test_failing.fail_at=2", "--db", db, "--endpoint", endpoint, "--no-progress"])
    assert code == 1  # some episodes failed
    assert "planner daemons behind" in capsys.readouterr().err
    with Store(db) as store:
        by_agent = {r.key.agent: store.episodes(run_id=r.id) for r in store.runs()}
        assert {r.transport for r in store.runs()} == {f"zenoh {endpoint}"}
    failed = [e for e in by_agent["test_failing"] if e.status == "failed"]
    assert failed and all(e.seed % 2 == 1 for e in failed)
    assert all("DecisionFailed" in e.error and "failed at step" in e.error and "exploded on purpose" in e.error
               for e in failed)
    assert [e.status for e in by_agent["random"]] == ["ok"] * 4


def test_overrun_noops_are_counted_in_the_summary(tmp_path: Path) -> None:
    """Decisions a daemon answered with noop after a deadline overrun (``diagnostics["fallback"]``) are counted."""
    import dataclasses

    path = save_costly(tmp_path)

    class OverrunRunner(InProcessRunner):
        def run(self, jobs):  # type: ignore[no-untyped-def]
            for record in super().run(jobs):
                steps = [dataclasses.replace(s, diagnostics={"fallback": "overrun: ..."}) if s.t % 2 else s
                         for s in record.steps]
                yield dataclasses.replace(record, steps=tuple(steps))

    with Store(tmp_path / "r.sqlite") as store:
        specs = run_specs(["noop"], (4,), {})
        runner = OverrunRunner("test")
        jobs, summary = plan_jobs(store, specs, [InstanceRef(str(path))], 2, 0, runner.transport)
        evaluate(store, runner, jobs, summary, progress=False)
        horizon = costly_mdp().horizon
    assert summary.played == 2 and summary.overruns == 2 * (horizon // 2)
