"""``ippc compete`` (our own client) against ``ippc host``: on instance 1 of all 8 IPPC 2011 domains the totals the
client prints, the totals the server reports and the store agree, and the hosted rounds are exactly the episodes
``ippc evaluate`` plays with the same agent and seeds; the hosted runs replay and rank on the leaderboard."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from client.commands.cli import main
from client.results.episodes import episode_return
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import parse_instance_spec
from client.results.leaderboard import build
from client.results.replay import first_difference, mdp_for
from client.results.runners import InProcessRunner
from client.results.runs import run_specs
from client.results.store import Store
from tests.client.rddlsim.hosting import next_event, running_host

ROUNDS = 2
INSTANCES = [r.source for r in parse_instance_spec("ippc2011:1")]


def compete(server_address: tuple[str, int], instance: str, agent: str, capsys: pytest.CaptureFixture[str],
            *extra: str) -> tuple[list[float], float]:
    """Run ``ippc compete --local`` and read back the round rewards and the session total it printed."""
    host, port = server_address
    status = main(["compete", "--server", f"{host}:{port}", "--instance", instance, "--local", "--agent", agent,
                   "--client-name", f"ours-{agent}", "--evaluate-seeds", "--seed", "0", "--reply-timeout", "30",
                   *extra])
    out, err = capsys.readouterr()
    assert status == 0, err
    assert "warning" not in err and "add up" not in out, out + err
    rounds = [float(x) for x in re.findall(r"^round \d+: reward (\S+) in 40 turns", out, re.M)]
    total = float(re.search(r"^session total: (\S+) over", out, re.M).group(1))  # type: ignore[union-attr]
    return rounds, total


def test_compete_against_host_on_all_eight_domains_equals_evaluate(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "hosted.sqlite"
    server_totals: dict[str, str] = {}
    client_totals: dict[str, tuple[list[float], float]] = {}
    with running_host(db, INSTANCES, rounds=ROUNDS) as server:
        for instance in INSTANCES:
            client_totals[instance] = compete(server.address, instance, "random", capsys)
            server_totals[instance] = next_event(server, "session-end").detail
    with Store(db) as store:
        (run,) = store.runs()
        assert run.key.agent == "host:ours-random" and run.finished is not None
        hosted = {(e.instance, e.index): e for e in store.episodes(run_id=run.id)}
        for instance, (rounds, total) in client_totals.items():
            stored = [hosted[instance, i] for i in range(ROUNDS)]
            assert all(e.status == "ok" for e in stored)
            assert rounds == [e.total for e in stored]                       # client's rounds == store
            assert total == sum(e.total for e in stored)                     # client's total == store
            assert server_totals[instance] == f"total {total!r} over {ROUNDS} rounds"  # server's total == both
            mdp = mdp_for(store, instance)
            for e in stored:
                assert first_difference(mdp, e, store.steps(e.id)) is None   # replay --verify

        # the same agent and seeds through ippc evaluate: identical episodes
        specs = run_specs(["random"], [])
        jobs, summary = plan_jobs(store, specs, parse_instance_spec("ippc2011:1"), ROUNDS, 0, "local")
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)
        evaluated = {(e.instance, e.index): e for e in store.episodes(run_id=summary.run_ids[0])}
        assert set(evaluated) == set(hosted)
        for key, e in evaluated.items():
            h = hosted[key]
            assert (h.seed, h.total) == (e.seed, e.total), key
            ours, theirs = store.steps(h.id), store.steps(e.id)
            assert [s.action for s in ours] == [s.action for s in theirs], key
            assert [s.reward for s in ours] == [s.reward for s in theirs], key
            assert all(np.array_equal(a.state, b.state) for a, b in zip(ours, theirs, strict=True)), key
            assert np.array_equal(h.final_state, e.final_state)
            assert h.total == episode_return(s.reward for s in ours)
        board = build(store, "per-lookahead", "best", resamples=10)
        assert {"host:ours-random", "random"} <= set(board.entries)


def test_a_planner_through_compete_replays_its_evaluate_episodes(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "vbp.sqlite"
    instance = "sysadmin_inst_mdp__1"
    with running_host(db, [instance], rounds=1) as server:
        (reward,), total = compete(server.address, instance, "arollout", capsys, "--lookahead", "2")
        next_event(server, "session-end")
    with Store(db) as store:
        specs = run_specs(["arollout"], [2])
        jobs, summary = plan_jobs(store, specs, parse_instance_spec(instance), 1, 0, "local")
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)
        hosted, evaluated = (store.episodes(run_id=r.id)[0] for r in store.runs())
        assert hosted.total == evaluated.total == reward == total
        assert [s.action for s in store.steps(hosted.id)] == [s.action for s in store.steps(evaluated.id)]
