"""``ippc host`` under load and misbehaviour: concurrent sessions lose nothing; a client killed mid-round, malformed
XML or an unknown action fluent end only that session (logged), leaving its finished rounds and nothing half-stored;
an illegal action ends the round as in rddlsim; the session time limit ends the session as in rddlsim."""

from __future__ import annotations

import logging
import socket
import struct
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from client.commands.cli import main
from client.rddlsim import players
from client.rddlsim.bridge import Player, SessionInfo, SessionResult, play_session
from client.rddlsim.host import default_time_limit
from client.results.leaderboard import build
from client.results.render import render_text
from client.results.replay import first_difference, mdp_for
from client.results.runs import episode_seed
from client.results.store import Store
from client.stats import mean_se
from tests.client.rddlsim.hosting import (
    WAIT,
    ManualClock,
    RawClient,
    action,
    actions,
    hosted,
    next_event,
    running_host,
    session_request,
)

SYSADMIN = "sysadmin_inst_mdp__1"
GAME = "game_of_life_inst_mdp__1"
NOOP = actions()


def episodes_of(db: Path, client: str) -> list:
    with Store(db) as store:
        runs = [r for r in store.runs() if r.key.agent == f"host:{client}"]
        return [e for r in runs for e in store.episodes(run_id=r.id)]


def start_session(address: tuple[str, int], client: str, instance: str = SYSADMIN) -> RawClient:
    raw = RawClient(address)
    raw.send(session_request(instance, client))
    assert raw.receive_xml().tag == "session-init"
    return raw


def play_turns(raw: RawClient, count: int, first_round_request: bool = True) -> ET.Element:
    """Request a round (optionally) and answer ``count`` turns with noop; returns the message after the last."""
    if first_round_request:
        raw.send("<round-request/>")
        assert raw.receive_xml().tag == "round-init"
        assert raw.receive_xml().tag == "turn"
    message = None
    for _ in range(count):
        raw.send(NOOP)
        message = raw.receive_xml()
    assert message is not None
    return message


def test_eight_concurrent_clients_finish_three_rounds_with_nothing_lost(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    together = threading.Barrier(8, timeout=WAIT)  # every session is open before any plays a round
    results: dict[int, SessionResult] = {}
    errors: list[BaseException] = []
    names = ["a", "b", "c", "d", "e", "f", "twin", "twin"]  # two sessions of one client on one instance

    def player(i: int) -> Callable[[SessionInfo], Player]:
        def make(info: SessionInfo) -> Player:
            together.wait()
            if i % 2:
                return players.noop_player(info)
            return players.local_player(hosted(SYSADMIN if i < 4 else GAME).mdp, "random", seed=i)
        return make

    def client(i: int, address: tuple[str, int]) -> None:
        try:
            results[i] = play_session(address, SYSADMIN if i < 4 else GAME, player(i), client_name=names[i],
                                      reply_timeout=WAIT)
        except BaseException as exc:  # reported below
            errors.append(exc)

    with running_host(db, [SYSADMIN, GAME], rounds=3) as server:
        threads = [threading.Thread(target=client, args=(i, server.address)) for i in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(2 * WAIT)
        assert not errors, errors
        assert not any(t.is_alive() for t in threads)
    assert sorted(results) == list(range(8))
    for result in results.values():
        assert len(result.rounds) == 3 and result.consistent and result.total_reward == result.round_total
    for name in set(names):
        stored = episodes_of(db, name)
        sessions = [results[i] for i in range(8) if names[i] == name]
        assert len(stored) == 3 * len(sessions) and all(e.status == "ok" for e in stored)
        assert sorted(e.index for e in stored) == list(range(3 * len(sessions)))  # the twins hold 0-2 and 3-5
        assert sorted(e.total for e in stored) == sorted(r.reward for s in sessions for r in s.rounds)
        assert all(e.seed == episode_seed(0, e.instance, e.index) for e in stored)


def test_a_client_gone_mid_round_leaves_its_finished_rounds_and_the_server_serving(tmp_path: Path,
                                                                                  caplog: pytest.LogCaptureFixture
                                                                                  ) -> None:
    db = tmp_path / "h.sqlite"
    caplog.set_level(logging.INFO, logger="ippc.host")
    with running_host(db, [SYSADMIN], rounds=3) as server:
        other = start_session(server.address, "bystander")          # a session in play beside it
        play_turns(other, 10)
        gone = start_session(server.address, "gone")
        assert play_turns(gone, 40).tag == "round-end"               # round 1 finished
        play_turns(gone, 7)                                          # round 2 half played
        gone.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        gone.close()                                                 # vanishes (a reset, as a killed process)
        assert "connection" in next_event(server, "session-error").detail
        assert play_turns(other, 30, first_round_request=False).tag == "round-end"  # the bystander plays on
        other.close()
        again = start_session(server.address, "gone")                # and the server still takes new sessions
        assert play_turns(again, 40).tag == "round-end"
        again.close()
    stored = episodes_of(db, "gone")
    with Store(db) as store:
        assert [(e.index, e.status, len(store.steps(e.id))) for e in stored] == [(0, "ok", 40), (1, "ok", 40)]
    # (index 1 is the next session's round 1: it continued after the round stored; round 2's 7 steps are nowhere)
    assert any("session 2 (gone" in r.message and "ended" in r.message for r in caplog.records)


def test_a_killed_compete_process_leaves_whole_rounds_only(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    with running_host(db, [SYSADMIN], rounds=30) as server:
        host, port = server.address
        process = subprocess.Popen([sys.executable, "-m", "client", "compete", "--server", f"{host}:{port}",
                                    "--instance", SYSADMIN, "--local", "--agent", "noop", "--client-name", "killed"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            stored_rounds = [next_event(server, "round-stored").round_num]
        finally:
            process.kill()
            process.wait(WAIT)
        assert next_event(server, "session-error").client == "killed"
    stored = episodes_of(db, "killed")
    assert stored_rounds == [1] and 1 <= len(stored) < 30
    with Store(db) as store:
        mdp = mdp_for(store, SYSADMIN)
        for e in stored:  # every stored round is whole and replays
            assert e.status == "ok" and first_difference(mdp, e, store.steps(e.id)) is None


def test_malformed_xml_or_an_unknown_action_fluent_ends_only_that_session(tmp_path: Path,
                                                                          caplog: pytest.LogCaptureFixture) -> None:
    db = tmp_path / "h.sqlite"
    caplog.set_level(logging.WARNING, logger="ippc.host")
    with running_host(db, [SYSADMIN], rounds=2) as server:
        bystander = start_session(server.address, "bystander")
        play_turns(bystander, 3)
        bad = start_session(server.address, "malformed")
        assert play_turns(bad, 40).tag == "round-end"
        play_turns(bad, 2)
        bad.send("<actions><action><action-name>reboot</action-name>")
        assert bad.closed_by_server()
        assert "malformed client message" in next_event(server, "session-error").detail
        fly = start_session(server.address, "flier")
        play_turns(fly, 1)
        fly.send(actions(action("fly", "c1")))
        assert fly.closed_by_server()  # rddlsim: a NullPointerException, the session dropped
        assert "'fly'" in next_event(server, "session-error").detail
        wrong = start_session(server.address, "wrong-root")
        wrong.send(NOOP)  # actions where a round-request is expected (rddlsim exits its JVM here)
        assert wrong.closed_by_server()
        assert "<round-request> was expected" in next_event(server, "session-error").detail
        assert play_turns(bystander, 37, first_round_request=False).tag == "round-end"
        bystander.close()
    assert [(e.index, e.status) for e in episodes_of(db, "malformed")] == [(0, "ok")]
    assert episodes_of(db, "flier") == [] and episodes_of(db, "wrong-root") == []
    assert sum("malformed client message" in r.message for r in caplog.records) == 1


def test_an_illegal_action_ends_the_round_as_in_rddlsim(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "h.sqlite"
    with running_host(db, [SYSADMIN], rounds=2) as server:
        raw = start_session(server.address, "greedy")
        raw.send("<round-request/>")
        raw.receive_xml(), raw.receive_xml()
        rewards = []
        for _ in range(2):
            raw.send(NOOP)
            rewards.append(float(raw.receive_xml().findtext("immediate-reward") or "nan"))
        raw.send(actions(action("reboot", "c1"), action("reboot", "c2")))  # 2 non-default actions, max 1
        end = raw.receive_xml()
        assert end.tag == "round-end"
        assert (end.findtext("round-num"), end.findtext("turns-used")) == ("0", "2")
        assert float(end.findtext("round-reward") or "nan") == sum(rewards)
        assert play_turns(raw, 40).tag == "round-end"  # the session goes on with the next round
        assert raw.receive_xml().tag == "session-end"
        raw.close()
        next_event(server, "session-end")
    first, second = episodes_of(db, "greedy")
    assert (first.status, first.cut_reason, first.cut_at, second.status) == ("cut", "illegal-action", 2, "ok")
    assert "Number of non-default actions (2) exceeds limit (1)" in (first.error or "")
    assert first.total == sum(rewards)  # the partial sum, as rddlsim's round-end and session total count it
    with Store(db) as store:
        steps = store.steps(first.id)
        assert [s.reward for s in steps] == rewards
        mdp = mdp_for(store, SYSADMIN)
        assert first_difference(mdp, first, steps) is None
        assert "return" in (first_difference(mdp, replace(first, total=first.total + 1), steps) or "")
        assert "cut at step 3" in (first_difference(mdp, replace(first, cut_at=3), steps) or "")
    assert_ranked_with_cut(db, "host:greedy", SYSADMIN, [first.total, second.total], 1)
    capsys.readouterr()
    assert main(["replay", "--db", str(db), "--run", str(first.run_id), "--verify"]) == 0
    out = capsys.readouterr().out
    assert "2 steps (cut at step 2: illegal-action)" in out and "2 episodes replay identically" in out


def test_an_illegal_first_action_cuts_the_round_at_step_0(tmp_path: Path) -> None:
    """rddlsim breaks out of the turn loop before any step is applied: round-end with 0 turns and reward 0.0; the
    round is a cut episode with no steps, its final state the initial one, and it replays."""
    db = tmp_path / "h.sqlite"
    with running_host(db, [SYSADMIN], rounds=1) as server:
        raw = start_session(server.address, "hasty")
        raw.send("<round-request/>")
        raw.receive_xml(), raw.receive_xml()
        raw.send(actions(action("reboot", "c1"), action("reboot", "c2"), action("reboot", "c3")))
        end = raw.receive_xml()
        assert (end.tag, end.findtext("turns-used"), end.findtext("round-reward")) == ("round-end", "0", "0.0")
        session_end = raw.receive_xml()
        assert (session_end.tag, session_end.findtext("rounds-used")) == ("session-end", "1")
        raw.close()
        assert "cut at step 0 (illegal-action)" in next_event(server, "round-stored").detail
    (episode,) = episodes_of(db, "hasty")
    assert (episode.status, episode.cut_reason, episode.cut_at, episode.total) == ("cut", "illegal-action", 0, 0.0)
    assert "Number of non-default actions (3) exceeds limit (1)" in (episode.error or "")
    with Store(db) as store:
        mdp = mdp_for(store, SYSADMIN)
        assert store.steps(episode.id) == []
        assert episode.final_state is not None and (episode.final_state == mdp.init_state).all()
        assert first_difference(mdp, episode, []) is None
    with Store(db, readonly=True) as store:
        cell = build(store, "per-lookahead", resamples=20).cells["host:hasty", SYSADMIN]
    assert (cell.episodes, cell.cut, cell.mean) == (1, 1, 0.0)


def test_the_time_limit_used_up_on_the_last_step_leaves_a_full_round(tmp_path: Path) -> None:
    """The round the time ran out in had all its steps: an ok episode (not cut), and the session ends after it."""
    db = tmp_path / "h.sqlite"
    clock = ManualClock()
    with running_host(db, [SYSADMIN], rounds=3, time_limit=0.001, clock=clock) as server:
        raw = start_session(server.address, "just-in-time")
        play_turns(raw, 39)
        clock.advance(0.003)
        raw.send(NOOP)
        end = raw.receive_xml()
        assert (end.tag, end.findtext("turns-used")) == ("round-end", "40")
        session_end = raw.receive_xml()
        assert (session_end.tag, session_end.findtext("rounds-used")) == ("session-end", "1")
        raw.close()
    (episode,) = episodes_of(db, "just-in-time")
    assert (episode.status, episode.cut_reason, episode.cut_at, episode.error) == ("ok", None, None, None)
    with Store(db) as store:
        assert len(store.steps(episode.id)) == 40


def test_a_cut_round_the_store_refuses_is_not_half_stored(tmp_path: Path) -> None:
    """Writing a cut round fails after its episode row and first step (a trigger aborts its second step): the
    transaction leaves nothing of it, no round-end is sent, and only that session ends."""
    db = tmp_path / "h.sqlite"
    with running_host(db, [SYSADMIN], rounds=2) as server:
        with Store(db) as store:
            store.conn.execute("CREATE TRIGGER refuse BEFORE INSERT ON steps WHEN NEW.t = 1 "
                               "BEGIN SELECT RAISE(ABORT, 'the disk is full'); END")
        raw = start_session(server.address, "unlucky")
        play_turns(raw, 2)
        raw.send(actions(action("reboot", "c1"), action("reboot", "c2")))  # cut at step 2
        assert raw.closed_by_server()
        raw.close()
        assert "the disk is full" in next_event(server, "session-error").detail
        bystander = start_session(server.address, "bystander")
        assert play_turns(bystander, 1).tag == "turn"
        bystander.close()
    assert episodes_of(db, "unlucky") == []
    with Store(db) as store:
        assert store.conn.execute("SELECT COUNT(*) FROM steps").fetchone()[0] == 0


def assert_ranked_with_cut(db: Path, entry: str, instance: str, totals: list, cut: int) -> None:
    """The leaderboard counts the cut rounds at their partial totals, ranks the entry and says how many were cut."""
    with Store(db, readonly=True) as store:
        board = build(store, "per-lookahead", resamples=20)
    cell = board.cells[entry, instance]
    assert (cell.episodes, cell.cut, cell.mean) == (len(totals), cut, mean_se(totals)[0])
    assert board.overall[entry].rank == 1 and board.failed == {}
    text = render_text(board)
    assert f"cut={cut}" in text and f"({cut} of {len(totals)} episodes cut)" in text


def test_actions_are_read_as_rddlsim_reads_them(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    sent = [actions(action("reboot", "$c3")),                    # $c3 is c3
            actions(action("reboot", "c4", value="TRUE")),       # Boolean.valueOf: any case
            actions(action("reboot", "c5", value="1")),          # ... and 1 is false
            actions(action("reboot", "c99")),                    # an unknown object: no effect
            actions(action("reboot")),                           # a missing argument: no effect
            "<actions/>"]
    with running_host(db, [SYSADMIN], rounds=1) as server:
        raw = start_session(server.address, "reader")
        raw.send("<round-request/>")
        raw.receive_xml(), raw.receive_xml()
        raw.send("<resource-request/>")
        note = raw.receive_xml()
        assert note.tag == "resource-notification" and note.findtext("memory-left") == "enough"
        for text in sent:
            raw.send(text)
            raw.receive_xml()
        play_turns(raw, 40 - len(sent) - 1, first_round_request=False)
        raw.send(NOOP)
        assert raw.receive_xml().tag == "round-end"
        raw.close()
    (episode,) = episodes_of(db, "reader")
    mdp = hosted(SYSADMIN).mdp
    with Store(db) as store:
        names = [mdp.action_name(s.action) for s in store.steps(episode.id)][:len(sent)]
    assert names == ["reboot(c3)", "reboot(c4)", "noop", "noop", "noop", "noop"]


def test_the_session_time_limit_ends_the_session_after_the_step_that_used_it_up(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    clock = ManualClock()  # the server's only clock: time passes when the test says so, never on its own
    with running_host(db, [SYSADMIN], rounds=3, time_limit=0.001, clock=clock) as server:
        raw = start_session(server.address, "slow")
        assert play_turns(raw, 40).tag == "round-end"
        play_turns(raw, 4)
        clock.advance(0.003)  # the client thinks past the session's 1 ms on turn 5
        raw.send(NOOP)
        end = raw.receive_xml()
        assert (end.tag, end.findtext("turns-used"), end.findtext("round-num")) == ("round-end", "5", "1")
        assert int(end.findtext("time-left") or "0") == -2  # ms
        session_end = raw.receive_xml()
        assert (session_end.tag, session_end.findtext("rounds-used")) == ("session-end", "2")
        total = float(session_end.findtext("total-reward") or "nan")
        assert raw.closed_by_server()
        raw.close()
    first, second = episodes_of(db, "slow")
    assert first.status == "ok" and "time limit" in (second.error or "")
    assert (second.status, second.cut_reason, second.cut_at) == ("cut", "time-limit", 5)
    with Store(db) as store:
        steps = store.steps(second.id)
        assert len(steps) == 5 and second.total == sum(s.reward for s in steps)
        assert first_difference(mdp_for(store, SYSADMIN), second, steps) is None
    assert first.total + second.total == pytest.approx(total)  # the session total counts the cut round, as rddlsim
    assert_ranked_with_cut(db, "host:slow", SYSADMIN, [first.total, second.total], 1)
    assert default_time_limit(30) == 18 * 60


def test_a_request_for_an_unknown_instance_is_closed_without_a_reply(tmp_path: Path) -> None:
    with running_host(tmp_path / "h.sqlite", [SYSADMIN], rounds=1) as server:
        for request in (session_request("nope_inst_mdp__1", "x"), "<session-request><problem-name>"
                        f"{SYSADMIN}</problem-name></session-request>", "not xml"):
            raw = RawClient(server.address)
            raw.send(request)
            assert raw.closed_by_server()
            raw.close()
            next_event(server, "session-error")
        raw = start_session(server.address, "after")
        raw.close()
    assert episodes_of(tmp_path / "h.sqlite", "x") == []


def test_a_clients_run_is_named_by_what_it_says_of_itself(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    with running_host(db, [SYSADMIN], rounds=1) as server:
        for extra in ("", "<client-version>2.1</client-version>"):
            raw = RawClient(server.address)
            raw.send(session_request(SYSADMIN, "mine", extra=extra))
            assert raw.receive_xml().tag == "session-init"
            assert play_turns(raw, 40).tag == "round-end"
            raw.close()
    with Store(db) as store:
        keys = sorted((r.key.agent, r.key.options, r.key.lookahead) for r in store.runs())
        labels = sorted(r.key.label for r in store.runs())
    assert keys == [("host:mine", '{"client-version":"2.1"}', 0), ("host:mine", "{}", 0)]
    assert labels == ["host:mine", "host:mine[client-version=2.1]"]
