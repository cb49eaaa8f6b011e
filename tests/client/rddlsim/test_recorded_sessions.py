"""The bridge against replays of the two recorded rddlsim sessions: every client message well-formed and in order."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from client.rddlsim.bridge import Player, SessionInfo, play_session
from client.rddlsim.players import compile_task, local_player
from client.rddlsim.protocol import ground_name
from planner.rddl import catalog
from tests.client.rddlsim.fakes import Entry, ReplayServer, canonical, load_recording

RECORDINGS = ("noop_sysadmin1_3rounds.log", "random_client.log")
SYSADMIN1_ACTIONS = frozenset(f"reboot(c{i})" for i in range(1, 11))


def recorded_actions(entries: list[Entry]) -> list[dict[str, bool]]:
    """The action messages the recorded client sent, in order, as decider answers."""
    answers = []
    for entry in entries:
        if entry.direction == "C>S" and entry.text is not None and canonical(entry.text)[0] == "actions":
            answers.append({ground_name(name, args): value == "true" for name, args, value in canonical(entry.text)[1]})
    return answers


def recorded_states(entries: list[Entry]) -> list[dict[str, bool]]:
    """The states of the recorded turns, read independently of the bridge's parser."""
    states = []
    for entry in entries:
        if entry.direction == "S>C" and entry.text is not None and "<turn>" in entry.text:
            root = ET.fromstring(entry.text.encode())
            states.append({f"{f.findtext('fluent-name')}({f.findtext('fluent-arg')})":
                           f.findtext("fluent-value") == "true" for f in root.iter("observed-fluent")})
    return states


def recorded_round_rewards(entries: list[Entry]) -> list[float]:
    return [float(m) for e in entries if e.direction == "S>C" and e.text
            for m in re.findall(r"<round-reward>([^<]+)</round-reward>", e.text)]


def recorded_turn_times(entries: list[Entry]) -> list[float]:
    """The time-left of each recorded turn, in seconds."""
    return [float(m) / 1000 for e in entries if e.direction == "S>C" and e.text and "<turn>" in e.text
            for m in re.findall(r"<turn><turn-num>\d+</turn-num><time-left>([^<]+)</time-left>", e.text)]


def scripted_player(answers: list[dict[str, bool]], seen: list[tuple[dict[str, bool], int, float | None]]) -> Player:
    queue = list(answers)

    def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        seen.append((state, steps_left, time_left))
        return queue.pop(0)

    return Player(decide=decide, horizon=40, state_fluents=frozenset(f"running(c{i})" for i in range(1, 11)),
                  action_fluents=SYSADMIN1_ACTIONS, max_nondef_actions=1)


@pytest.mark.parametrize(("recording", "framing"), [(RECORDINGS[0], "nul"), (RECORDINGS[1], "nul"),
                                                    (RECORDINGS[0], "auto")])
def test_replayed_session_gets_the_recorded_messages_in_order(recording: str, framing: str) -> None:
    entries = load_recording(recording)
    server = ReplayServer(entries)
    seen: list[tuple[dict[str, bool], int, float | None]] = []
    infos: list[SessionInfo] = []

    def make_player(info: SessionInfo) -> Player:
        infos.append(info)
        return scripted_player(recorded_actions(entries), seen)

    result = play_session(server.address, "sysadmin_inst_mdp__1", make_player, client_name="pytest",
                          framing=framing, probe_seconds=0.2, reply_timeout=10)
    server.join()
    client_messages = [e for e in entries if e.direction == "C>S" and e.text is not None]
    assert len(server.received) == len(client_messages)
    # the bridge saw the recorded states and counted steps down from the horizon
    assert [s for s, _, _ in seen] == recorded_states(entries)
    assert [k for _, k, _ in seen] == [40 - t for _ in range(3) for t in range(40)]
    assert [t for _, _, t in seen] == recorded_turn_times(entries) and len(seen) == 120
    # rewards: the server's round rewards, which the immediate rewards add up to
    assert [r.reward for r in result.rounds] == recorded_round_rewards(entries)
    assert result.consistent and all(r.reward_sum is not None for r in result.rounds)
    assert result.total_reward == pytest.approx(sum(recorded_round_rewards(entries)))
    assert result.framing == "nul" and [r.turns for r in result.rounds] == [40, 40, 40]
    # the task was decoded: the sysadmin domain and instance 1
    task = infos[0].task
    assert task is not None and task.domain_text.lstrip("/\n ").count("domain sysadmin_mdp") == 1
    assert "instance sysadmin_inst_mdp__1" in task.instance_text and "domain sysadmin_mdp {" not in task.instance_text


def strip_2011(text: str) -> str:
    """The IPPC 2011 server: no task, no time-left or immediate-reward; time-used in round-end and session-end."""
    text = re.sub(r"<task>[^<]*</task>", "", text)
    text = re.sub(r"<immediate-reward>[^<]*</immediate-reward>", "", text)
    if "<round-end>" in text or "<session-end>" in text:
        return re.sub(r"<time-left>[^<]*</time-left>", "<time-used>12</time-used>", text)
    return re.sub(r"<time-left>[^<]*</time-left>", "", text)


def test_replay_in_the_2011_dialect_without_task_or_rewards() -> None:
    """No task in session-init: the local player compiles the shipped instance, whose names match rddlsim's."""
    entries = load_recording("noop_sysadmin1_3rounds.log")
    server = ReplayServer(entries, transform=strip_2011)
    infos: list[SessionInfo] = []
    times: list[float | None] = []

    def make_player(info: SessionInfo) -> Player:
        infos.append(info)
        player = local_player(compile_task(info), "noop")
        decide = player.decide
        player.decide = lambda state, steps, time_left: times.append(time_left) or decide(state, steps, time_left)
        return player

    result = play_session(server.address, "sysadmin_inst_mdp__1", make_player, reply_timeout=10)
    server.join()
    assert infos[0].task is None and times == [None] * 120
    assert [r.reward for r in result.rounds] == recorded_round_rewards(entries)
    assert all(r.reward_sum is None for r in result.rounds) and result.consistent


def test_transcript_records_the_session_in_the_recordings_format(tmp_path: Path) -> None:
    entries = load_recording("random_client.log")
    path = tmp_path / "session.log"
    with path.open("w") as stream:
        server = ReplayServer(entries)
        first = play_session(server.address, "sysadmin_inst_mdp__1", lambda info: scripted_player(
            recorded_actions(entries), []), transcript=stream, reply_timeout=10)
        server.join()
    written = load_recording(path)
    assert [e.text for e in written if e.direction == "S>C"] == \
        [e.text for e in entries if e.direction == "S>C" and e.text is not None]
    assert [canonical(e.text) for e in written if e.direction == "C>S"] == \
        [canonical(e.text) for e in entries if e.direction == "C>S" and e.text is not None]
    assert written[-1].text is not None and "<session-end>" in written[-1].text  # the client closes after it
    # the transcript is itself a recording that replays to the same session
    again = ReplayServer(written)
    second = play_session(again.address, "sysadmin_inst_mdp__1", lambda info: scripted_player(
        recorded_actions(written), []), reply_timeout=10)
    again.join()
    assert [r.reward for r in second.rounds] == [r.reward for r in first.rounds]


def test_compiled_rewards_equal_rddlsims_immediate_rewards() -> None:
    """Through the bridge's state and action names, our R(s, a) equals every reward the real rddlsim reported."""
    entries = load_recording("random_client.log")
    mdp = catalog.load("sysadmin_inst_mdp__1")
    steps: list[tuple[dict[str, bool], list[str]]] = []
    server = ReplayServer(entries)
    play_session(server.address, "sysadmin_inst_mdp__1", lambda info: scripted_player(recorded_actions(entries), []),
                 on_turn=lambda r, t, state, true: steps.append((state, true)), reply_timeout=10)
    server.join()
    reported = [float(m) for e in entries if e.direction == "S>C" and e.text
                for m in re.findall(r"<(?:turn|round-end)>.*<immediate-reward>([^<]+)</immediate-reward>", e.text)]
    # turn k carries R(s_{k-1}, a_{k-1}); turn 1 carries 0.0; the round-end carries the last step's reward
    rewards = [x for k, x in enumerate(reported) if k % 41 != 0]
    assert len(rewards) == len(steps) == 120
    for (state, true), reward in zip(steps, rewards, strict=True):
        vector = [int(state[name]) for name in mdp.state_names]
        row = [name in true for name in mdp.action_fluents]
        index = next(k for k, a in enumerate(mdp.actions.tolist()) if a == row)
        assert mdp.reward(vector, index) == pytest.approx(reward)
    assert any(true for _, true in steps) and len({r for r in rewards}) > 5
