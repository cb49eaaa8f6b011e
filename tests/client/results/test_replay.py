"""Replay: stored episodes re-simulate identically; corrupted actions, states and returns are caught where they are."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import pytest

from client.commands.cli import main
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import InstanceRef
from client.results.replay import first_difference, mdp_for, resimulate, select_episodes
from client.results.runners import InProcessRunner
from client.results.runs import run_specs
from client.results.store import Store
from planner.mdp import RewardTerm
from tests.client.results.eval_fixtures import costly_mdp, save_costly


@pytest.fixture
def stored(tmp_path: Path) -> Path:
    """A store with 4 episodes of random and noop on the 'costly' MDP."""
    path = save_costly(tmp_path)
    db = tmp_path / "r.sqlite"
    with Store(db) as store:
        jobs, summary = plan_jobs(store, run_specs(["random", "noop"], []), [InstanceRef(str(path))], 4, 3, "local")
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)
    return db


def random_episode(db: Path, index: int = 1) -> tuple[int, int]:
    """(episode id, run id) of episode ``index`` of the random agent."""
    conn = sqlite3.connect(db)
    row = conn.execute("SELECT e.id, e.run_id FROM episodes e JOIN runs r ON r.id = e.run_id "
                       "WHERE r.agent = 'random' AND e.idx = ?", (index,)).fetchone()
    conn.close()
    return int(row[0]), int(row[1])


def corrupt(db: Path, sql: str, *args: object) -> None:
    conn = sqlite3.connect(db)
    conn.execute(sql, args)
    conn.commit()
    conn.close()


def test_every_stored_episode_replays_identically(stored: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Store(stored) as store:
        for run in store.runs():
            for episode in store.episodes(run_id=run.id):
                assert first_difference(mdp_for(store, episode.instance), episode, store.steps(episode.id)) is None
    _, run = random_episode(stored)
    assert main(["replay", "--db", str(stored), "--run", str(run), "--verify"]) == 0
    assert "4 episodes replay identically" in capsys.readouterr().out


def test_a_corrupted_action_fails_verify_at_that_step(stored: Path, capsys: pytest.CaptureFixture[str]) -> None:
    episode_id, run = random_episode(stored)
    with Store(stored) as store:
        original = store.steps(episode_id)[7].action
    corrupt(stored, "UPDATE steps SET action = ? WHERE episode_id = ? AND t = 7", (original + 1) % 4, episode_id)
    assert main(["replay", "--db", str(stored), "--run", str(run), "--episode", "1", "--verify"]) == 1
    err = capsys.readouterr().err
    assert f"MISMATCH episode 1 of run {run}" in err and "step 7: reward" in err
    # the other episodes of the run still verify, and the failure names only this one
    assert main(["replay", "--db", str(stored), "--run", str(run)]) == 1
    assert "1 of 4 episodes do not replay identically" in capsys.readouterr().err


def test_an_illegal_stored_action_is_named(stored: Path) -> None:
    episode_id, run = random_episode(stored)
    corrupt(stored, "UPDATE steps SET action = 9 WHERE episode_id = ? AND t = 3", episode_id)
    with Store(stored) as store:
        [episode] = select_episodes(store, run, 1)
        problem = first_difference(costly_mdp(), episode, store.steps(episode_id))
    assert problem == "step 3: illegal action index 9: costly has 4 legal actions (stored action is not legal)"


def test_a_corrupted_state_names_step_and_fluent(stored: Path) -> None:
    episode_id, run = random_episode(stored)
    with Store(stored) as store:
        state = store.steps(episode_id)[12].state.copy()
    state[1] = 1 - state[1]
    corrupt(stored, "UPDATE steps SET state = ? WHERE episode_id = ? AND t = 12", "".join(map(str, state)), episode_id)
    with Store(stored) as store:
        [episode] = select_episodes(store, run, 1)
        problem = first_difference(costly_mdp(), episode, store.steps(episode_id))
    assert problem == f"step 12: fluent x1 is {state[1]} in the store but {1 - state[1]} on replay"


def test_corrupted_final_state_return_or_missing_steps(stored: Path) -> None:
    episode_id, run = random_episode(stored)
    mdp = costly_mdp()
    with Store(stored) as store:
        [episode] = select_episodes(store, run, 1)
        steps = store.steps(episode_id)
        assert first_difference(mdp, episode, steps[:-1]) == "the episode has 39 stored steps, the horizon is 40"
        assert first_difference(mdp, episode, steps[1:]) == "the stored steps are not numbered 0, 1, 2, ..."
    corrupt(stored, "UPDATE episodes SET total = total + 1e-9 WHERE id = ?", episode_id)
    with Store(stored) as store:
        [episode] = select_episodes(store, run, 1)
        assert first_difference(mdp, episode, steps).startswith("return ")
    final = "".join(str(1 - v) for v in episode.final_state)
    corrupt(stored, "UPDATE episodes SET final_state = ? WHERE id = ?", final, episode_id)
    with Store(stored) as store:
        [episode] = select_episodes(store, run, 1)
        assert first_difference(mdp, episode, steps).startswith("final state after step 39: fluent x0 is")


def test_show_prints_actions_rewards_and_changes(stored: Path, capsys: pytest.CaptureFixture[str]) -> None:
    episode_id, run = random_episode(stored, 2)
    assert main(["replay", "--db", str(stored), "--run", str(run), "--episode", "2", "--show"]) == 0
    lines = capsys.readouterr().out.splitlines()
    with Store(stored) as store:
        steps = store.steps(episode_id)
        episode = store.episode(episode_id)
    replay = resimulate(costly_mdp(), episode.seed, [s.action for s in steps])
    assert lines[0].startswith(f"episode 2 of run {run} on costly: seed {episode.seed}, status ok")
    assert lines[1] == "  s0: x1"  # the initial state [0, 1, 0]
    body = [line for line in lines if line.startswith("  t=")]
    assert len(body) == 40
    mdp = costly_mdp()
    for t, line in enumerate(body):
        assert mdp.action_name(steps[t].action) in line and f"{steps[t].reward:10.4f}" in line
        before, after = replay.states[t], replay.states[t + 1]
        for i in range(3):
            if before[i] != after[i]:
                assert ("+" if after[i] else "-") + f"x{i}" in line
        if (before == after).all():
            assert "(no change)" in line


def test_replay_errors(stored: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", "--db", str(stored), "--run", "42"]) == 2
    assert "has no run 42; runs are 1, 2" in capsys.readouterr().err
    assert main(["replay", "--db", str(stored), "--run", "1", "--episode", "99"]) == 2
    assert "run 1 has no episode 99" in capsys.readouterr().err
    assert main(["replay", "--db", str(tmp_path / "none.sqlite"), "--run", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    costly_mdp(horizon=30).save(tmp_path / "costly.npz")  # the instance file changed since the evaluation
    assert main(["replay", "--db", str(stored), "--run", "1"]) == 2
    assert "now compiles to other state fluents or another horizon" in capsys.readouterr().err


def test_an_instance_that_changed_is_replayed_with_a_warning(stored: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    _, run = random_episode(stored)
    same = costly_mdp()
    dataclasses.replace(same, metadata={"domain_file": "/elsewhere/domain.rddl"}).save(tmp_path / "costly.npz")
    assert main(["replay", "--db", str(stored), "--run", str(run)]) == 0  # metadata is not part of the fingerprint
    assert "warning" not in capsys.readouterr().err
    cheaper = RewardTerm((), same.rewards[-1].action_class, same.rewards[-1].table * 0.5)
    dataclasses.replace(same, rewards=(*same.rewards[:-1], cheaper)).save(tmp_path / "costly.npz")
    assert main(["replay", "--db", str(stored), "--run", str(run)]) == 1
    err = capsys.readouterr().err
    assert "warning: instance costly now compiles to a different MDP" in err and ": reward " in err


def test_a_shipped_instance_replays_after_recompiling(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Catalog instances are stored by name and fingerprint; replay recompiles them and checks both."""
    db = str(tmp_path / "shipped.sqlite")
    assert main(["evaluate", "--agents", "random", "--instances", "sysadmin:1", "--episodes", "2", "--db", db,
                 "--local", "--no-progress"]) == 0
    with Store(db) as store:
        record = store.instance("sysadmin_inst_mdp__1")
        assert (record.source, record.domain, record.horizon) == ("catalog", "sysadmin", 40)
        [run] = store.runs()
    assert main(["replay", "--db", db, "--run", str(run.id), "--verify"]) == 0
    assert "2 episodes replay identically" in capsys.readouterr().out
    assert main(["replay", "--db", db, "--run", str(run.id), "--episode", "0", "--show"]) == 0
    shown = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  t=")]
    with Store(db) as store:
        mdp = mdp_for(store, "sysadmin_inst_mdp__1")
        steps = store.steps(store.episodes(run_id=run.id)[0].id)
    assert len(shown) == 40
    assert all(line.split()[1] == mdp.action_name(step.action) for line, step in zip(shown, steps, strict=True))


def test_a_sample_across_runs_is_seeded_and_verified(stored: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Store(stored) as store:
        every = [e.id for e in store.episodes()]
        drawn = [[e.id for e in select_episodes(store, None, sample=3, seed=s)] for s in (0, 0, 1, 2, 3)]
        assert drawn[0] == drawn[1]  # the draw is a function of the seed
        assert all(len(d) == 3 == len(set(d)) and d == sorted(d) and set(d) <= set(every) for d in drawn)
        assert len({tuple(d) for d in drawn}) > 1  # and not the same three whatever the seed
        assert {e.run_id for d in drawn for e in store.episodes() if e.id in d} == {r.id for r in store.runs()}
        assert [e.id for e in select_episodes(store, None, sample=100)] == every  # N above the count: all of them
    assert main(["replay", "--db", str(stored), "--sample", "5", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "5 episodes replay identically" in out and out.count("ok episode") == 5
    episode_id, _ = random_episode(stored)
    corrupt(stored, "UPDATE steps SET reward = reward + 1 WHERE episode_id = ? AND t = 0", episode_id)
    assert main(["replay", "--db", str(stored), "--sample", "8"]) == 1  # all 8 drawn: the corrupted one is among them
    assert "1 of 8 episodes do not replay identically" in capsys.readouterr().err


def test_replay_needs_a_selection_and_a_positive_sample(stored: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", "--db", str(stored)]) == 2
    assert "name a run with --run, or draw episodes from every run with --sample N" in capsys.readouterr().err
    assert main(["replay", "--db", str(stored), "--sample", "0"]) == 2
    assert "--sample must be at least 1 (got 0)" in capsys.readouterr().err
