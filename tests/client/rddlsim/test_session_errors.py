"""The session loop's error paths: each failure is a clear exception naming what happened and where, with no hang."""

from __future__ import annotations

import socket
from collections.abc import Callable
from pathlib import Path

import pytest

from client.commands.cli import main
from client.rddlsim.bridge import Player, SessionInfo, SessionResult, parse_address, play_session
from client.rddlsim.players import noop_player
from client.rddlsim.protocol import (
    ActionError,
    ConnectError,
    DeciderError,
    EarlyRoundEnd,
    ProtocolError,
    RDDLSimError,
    ReplyTimeout,
    ServerClosed,
    ServerErrorMessage,
    TaskText,
)
from tests.client.rddlsim.fakes import Connection, ReplayServer, ThreadedServer, load_recording, server_messages

SERVER = server_messages("noop_sysadmin1_3rounds.log")
SESSION_INIT, ROUND_INIT, TURNS = SERVER[0], SERVER[1], SERVER[2:42]
ROUND_END = SERVER[42]
SESSION_END = SERVER[-1]
REBOOTS = frozenset(f"reboot(c{i})" for i in range(1, 11))
RUNNING = frozenset(f"running(c{i})" for i in range(1, 11))


def opening(conn: Connection, turns: int) -> None:
    """Session request/init, round request/init, then ``turns`` turns each answered by the client."""
    assert conn.receive() is not None
    conn.send(SESSION_INIT)
    assert conn.receive() is not None
    conn.send(ROUND_INIT)
    for turn in TURNS[:turns]:
        conn.send(turn)
        assert conn.receive() is not None


def run(script: Callable[[Connection], None], player: Callable[[SessionInfo], Player] = noop_player,
        **kwargs: object) -> ThreadedServer:
    server = ThreadedServer(script)
    kwargs.setdefault("reply_timeout", 10)
    try:
        play_session(server.address, "sysadmin_inst_mdp__1", player, **kwargs)  # type: ignore[arg-type]
    finally:
        server.join()
    return server


def test_server_error_message() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 1)
        conn.send("<error>FATAL SERVER ERROR: NO ACTIONS NODE</error>")

    with pytest.raises(ServerErrorMessage, match=r"NO ACTIONS NODE \(round 1, waiting for turn 2 or round-end\)"):
        run(script)


CUT_ROUND_END = ("<round-end><instance-name>sysadmin_inst_mdp__1</instance-name><client-name>ippc</client-name>"
                 "<round-num>0</round-num><round-reward>152.0</round-reward><turns-used>16</turns-used>"
                 "<time-left>-44</time-left><immediate-reward>9.0</immediate-reward></round-end>")


def played(script: Callable[[Connection], None], **kwargs: object) -> SessionResult:
    """``play_session`` with a noop player that knows the 40-step horizon, against ``script``."""
    server = ThreadedServer(script)
    player = Player(decide=lambda state, steps_left, time_left: {}, horizon=40)
    try:
        return play_session(server.address, "sysadmin_inst_mdp__1", lambda info: player,  # type: ignore[arg-type]
                            **{"reply_timeout": 10, **kwargs})
    finally:
        server.join()


def test_the_time_limit_ending_the_session_mid_round_is_reported_not_failed() -> None:
    """rddlsim's time limit: round-end after 16 turns with no time left, then session-end with the server's total."""
    def script(conn: Connection) -> None:
        opening(conn, 16)
        conn.send(CUT_ROUND_END)
        conn.send("<session-end><total-reward>152.0</total-reward><rounds-used>1</rounds-used></session-end>")

    result = played(script)
    assert [(r.round_num, r.reward, r.turns, r.turns_used, r.cut) for r in result.rounds] == [(1, 152.0, 16, 16, True)]
    assert (result.total_reward, result.total_text) == (152.0, "152.0")
    assert result.time_limited and result.cut_rounds == [1] and result.unplayed_rounds == [2, 3]


def test_a_round_cut_by_the_time_limit_without_session_end_is_an_error() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 16)
        conn.send(CUT_ROUND_END)
        assert conn.receive() is None  # the server neither ends the session nor hears from the client again

    with pytest.raises(EarlyRoundEnd, match=r"round 1 ended after 16 turns with time-left -44 ms: the session time "
                                            r"budget is exhausted, but the server did not end the session within "
                                            r"0.5 s \(after round 1\)") as caught:
        played(script, reply_timeout=0.5)
    assert [(r.round_num, r.turns, r.cut) for r in caught.value.partial.rounds] == [(1, 16, True)]


def full_round_end(round_index: int, time_left: str) -> str:
    return (f"<round-end><round-num>{round_index}</round-num><round-reward>254.0</round-reward><turns-used>40"
            f"</turns-used><time-left>{time_left}</time-left><immediate-reward>3.0</immediate-reward></round-end>")


def test_the_server_ending_the_session_after_a_full_round_out_of_time() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 40)
        conn.send(full_round_end(0, "-3"))
        conn.send("<session-end><total-reward>254.0</total-reward><rounds-used>1</rounds-used>"
                  "<time-left>-4</time-left></session-end>")

    result = played(script)
    assert result.total_reward == 254.0 and [r.cut for r in result.rounds] == [False]
    assert result.time_limited and result.cut_rounds == [] and result.unplayed_rounds == [2, 3]


def test_a_server_that_does_not_enforce_its_time_limit_plays_on() -> None:
    def script(conn: Connection) -> None:
        assert conn.receive() is not None
        conn.send(SESSION_INIT.replace("<num-rounds>3</num-rounds>", "<num-rounds>2</num-rounds>"))
        for index in range(2):
            assert conn.receive() is not None
            conn.send(ROUND_INIT.replace("<round-num>1</round-num>", f"<round-num>{index + 1}</round-num>"))
            for turn in TURNS:
                conn.send(turn)
                assert conn.receive() is not None
            conn.send(full_round_end(index, "-3"))
        conn.send("<session-end><total-reward>508.0</total-reward></session-end>")

    results = []
    player = Player(decide=lambda state, steps_left, time_left: {}, horizon=40)
    server = ThreadedServer(script)
    results.append(play_session(server.address, "sysadmin_inst_mdp__1", lambda info: player, reply_timeout=0.5))
    server.join()
    assert [r.out_of_time for r in results[0].rounds] == [True, True] and results[0].total_reward == 508.0


def test_early_round_end_when_the_server_rejects_an_action() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 1)
        conn.send("<round-end><round-num>0</round-num><round-reward>0.0</round-reward><turns-used>0</turns-used>"
                  "<time-left>1079000</time-left></round-end>")

    with pytest.raises(EarlyRoundEnd, match=r"applied 0 of the 1 actions sent.*rejected the last action"):
        run(script)


def test_early_round_end_before_the_horizon() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 30)
        conn.send("<round-end><round-reward>12.5</round-reward></round-end>")

    player = Player(decide=lambda state, steps_left, time_left: {}, horizon=40)
    with pytest.raises(EarlyRoundEnd, match=r"round 1 ended early after 30 of 40 turns"):
        run(script, lambda info: player)


def test_disconnect_mid_round() -> None:
    with pytest.raises(ServerClosed, match=r"server closed the connection "
                                           r"\(round 1, waiting for turn 6 or round-end\)"):
        run(lambda conn: opening(conn, 5))


def test_garbage_bytes_where_a_turn_is_expected() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 2)
        conn.send(b"\x01\x02\xffgarbage")

    with pytest.raises(ProtocolError, match=r"malformed server message .*garbage.*\(round 1, waiting for turn 3"):
        run(script)


def test_unknown_instance_closes_without_reply() -> None:
    with pytest.raises(ServerClosed, match=r"without a reply when it does not know the instance "
                                           r"'sysadmin_inst_mdp__1'"):
        run(lambda conn: conn.receive() and None)


def test_turns_out_of_order_and_messages_out_of_sequence() -> None:
    def skips(conn: Connection) -> None:
        opening(conn, 1)
        conn.send(TURNS[2])

    with pytest.raises(ProtocolError, match=r"turn 3 arrived, expected turn 2 \(round 1, turn 3\)"):
        run(skips)

    def ends(conn: Connection) -> None:
        assert conn.receive() is not None
        conn.send(SESSION_INIT)
        assert conn.receive() is not None
        conn.send(SESSION_END)

    with pytest.raises(ProtocolError, match=r"sent <session-end> where round-init was expected \(round 1, waiting"):
        run(ends)


def test_round_end_numbered_from_one_by_an_rddlsim_server() -> None:
    def script(conn: Connection) -> None:
        opening(conn, 40)
        conn.send(ROUND_END.replace("<round-num>0</round-num>", "<round-num>1</round-num>"))

    with pytest.raises(ProtocolError, match=r"round-end is numbered 1, expected 0 \(rddlsim numbers round-end from "
                                            r"0\) \(round 1, round-end\)"):
        run(script)


def test_a_silent_server_times_out() -> None:
    def script(conn: Connection) -> None:
        assert conn.receive() is not None
        assert conn.receive() is None  # wait until the client gives up and closes

    with pytest.raises(ReplyTimeout, match=r"no complete server message within 0.3 s.*\(waiting for session-init\)"):
        run(script, reply_timeout=0.3)


def test_refused_connection() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]
    with pytest.raises(ConnectError, match=rf"cannot connect to 127.0.0.1:{port} within 0.3 s"):
        play_session(("127.0.0.1", port), "x", noop_player, connect_timeout=0.3)


def scripted(answer: object) -> Callable[[SessionInfo], Player]:
    """A player whose decider always gives ``answer`` (which may be malformed)."""
    def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        return answer  # type: ignore[return-value]

    return lambda info: Player(decide=decide, action_fluents=REBOOTS, max_nondef_actions=1)


@pytest.mark.parametrize(("answer", "match"), [
    ({"reboot(c99)": True}, r"chose 'reboot\(c99\)', which is not an action fluent.*\(round 1, turn 1\)"),
    ({"fly(c1)": False}, r"chose 'fly\(c1\)'"),
    ({"reboot(c1)": True, "reboot(c2)": True}, r"set 2 action fluents true .*allows 1"),
    ({"reboot(c1)": 1}, r"set action 'reboot\(c1\)' to 1, not a bool"),
    (["reboot(c1)"], r"returned list, not a dict"),
    ({"reboot(c1": True}, r"not a ground fluent name"),
])
def test_bad_decider_answers_are_refused_before_sending(answer: object, match: str) -> None:
    sent: list[bytes | None] = []

    def script(conn: Connection) -> None:
        opening(conn, 0)
        conn.send(TURNS[0])
        sent.append(conn.receive())

    with pytest.raises(ActionError, match=match):
        run(script, scripted(answer))
    assert sent == [None]  # the client closed without sending the action


def test_a_failing_decider_is_reported_with_its_turn() -> None:
    def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        raise RuntimeError("planner daemon went away")

    with pytest.raises(DeciderError, match=r"the decider failed: RuntimeError: planner daemon went away "
                                           r"\(round 1, turn 1\)"):
        run(lambda conn: (opening(conn, 0), conn.send(TURNS[0]), conn.receive()) and None,
            lambda info: Player(decide=decide))

    def start_round(round_num: int, rounds_left: int) -> None:
        raise KeyError("no such session")

    with pytest.raises(DeciderError, match=r"starting the round failed: KeyError: 'no such session' \(round 1\)"):
        run(lambda conn: (conn.receive(), conn.send(SESSION_INIT), conn.receive()) and None,
            lambda info: Player(decide=decide, start_round=start_round))
    with pytest.raises(DeciderError, match=r"(?s)setting up the player failed: RDDLError: "
                                           r"session-init of sysadmin_inst_mdp__1:domain:41.*\(after session-init\)"):
        run(lambda conn: (conn.receive(), conn.send(SESSION_INIT), conn.receive()) and None,
            lambda info: local_player_from_text(info))


def local_player_from_text(info: SessionInfo) -> Player:
    """A player whose task text is broken: compiling it fails."""
    from client.rddlsim.players import compile_task

    assert info.task is not None
    task = TaskText(info.task.domain_text.replace("reward =", "reward := "), info.task.instance_text)
    broken = SessionInfo(info.instance, info.session_id, info.num_rounds, info.time_allowed_ms, task)
    compile_task(broken)
    raise AssertionError("the broken task compiled")


def test_state_fluents_are_checked_and_defaults_fill_omissions() -> None:
    omitted = TURNS[0].replace("<observed-fluent><fluent-name>running</fluent-name><fluent-arg>c3</fluent-arg>"
                               "<fluent-value>true</fluent-value></observed-fluent>", "")
    assert omitted != TURNS[0]
    states: list[dict[str, bool]] = []

    def script(conn: Connection) -> None:
        opening(conn, 0)
        conn.send(omitted)
        conn.receive()

    def record(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        states.append(state)
        return {}

    def player(defaults: dict[str, bool]) -> Callable[[SessionInfo], Player]:
        return lambda info: Player(decide=record, state_fluents=RUNNING, state_defaults=defaults)

    with pytest.raises(ProtocolError, match=r"omitted state fluent running\(c3\) and its default is unknown"):
        run(script, player({}))
    with pytest.raises(ServerClosed):
        run(script, player({"running(c3)": False}))
    assert states[0]["running(c3)"] is False and states[0]["running(c4)"] is True and len(states[0]) == 10
    with pytest.raises(ProtocolError, match=r"sent state fluent\(s\) the task does not have: running\(c1\)"):
        run(script, lambda info: Player(decide=lambda s, k, t: {}, state_fluents=frozenset({"running(c3)"})))
    numeric = TURNS[0].replace("<fluent-value>true</fluent-value>", "<fluent-value>3</fluent-value>", 1)

    def numeric_script(conn: Connection) -> None:
        opening(conn, 0)
        conn.send(numeric)

    with pytest.raises(ProtocolError, match=r"state fluent running\(c\d+\) has the value '3'; only boolean"):
        run(numeric_script)

    def pomdp_script(conn: Connection) -> None:
        opening(conn, 0)
        conn.send("<turn><turn-num>1</turn-num><time-left>5.0</time-left><immediate-reward>0.0</immediate-reward>"
                  "<no-observed-fluents/></turn>")

    with pytest.raises(ProtocolError, match=r"no observations \(a POMDP task\).*\(round 1, turn 1\)"):
        run(pomdp_script)


def test_server_addresses() -> None:
    assert parse_address("127.0.0.1:2323") == ("127.0.0.1", 2323) and parse_address("[::1]:80") == ("::1", 80)
    for bad in ("localhost", ":2323", "host:0", "host:http"):
        with pytest.raises(ValueError, match="is not HOST:PORT"):
            parse_address(bad)


def test_every_error_is_an_rddlsim_error_with_its_location() -> None:
    for cls in (ConnectError, ServerClosed, ReplyTimeout, ProtocolError, ServerErrorMessage, EarlyRoundEnd,
                ActionError, DeciderError):
        assert issubclass(cls, RDDLSimError)
        assert str(cls("boom", "round 2, turn 7")) == "boom (round 2, turn 7)"


# ------------------------------------------------------------------------------------------------------- CLI
def test_compete_command_prints_rounds_and_total(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    recording = load_recording("noop_sysadmin1_3rounds.log")
    server = ReplayServer(recording)
    host, port = server.address
    code = main(["compete", "--server", f"{host}:{port}", "--instance", "sysadmin_inst_mdp__1", "--agent", "noop",
                 "--local", "--client-name", "pytest", "--transcript", str(tmp_path / "t.log")])
    server.join()
    assert len(load_recording(tmp_path / "t.log")) == len([e for e in recording if e.text is not None])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert out[0] == "session 3: 3 rounds of sysadmin_inst_mdp__1, task from session-init"
    # rewards and the total exactly as the server wrote them
    assert [line.split(" in ")[0] for line in out[1:4]] == ["round 1: reward 254.0", "round 2: reward 83.0",
                                                            "round 3: reward 141.0"]
    assert out[4] == "session total: 478.0 over 3 rounds (server total, mean 159.333 per round)"


def test_compete_command_reports_an_error_after_the_rounds_played(capsys: pytest.CaptureFixture[str]) -> None:
    def script(conn: Connection) -> None:
        opening(conn, 40)
        conn.send(ROUND_END)
        assert conn.receive() is not None  # round-request of round 2, then the server dies

    server = ThreadedServer(script)
    host, port = server.address
    code = main(["compete", "--server", f"{host}:{port}", "--instance", "sysadmin_inst_mdp__1", "--agent", "noop",
                 "--local"])
    server.join()
    captured = capsys.readouterr()
    assert code == 1
    assert "round 1: reward 254.0 in 40 turns" in captured.out
    assert "session total: 254.0 over 1 round (sum of the rounds played" in captured.out
    assert "ServerClosed: the server closed the connection (round 2, waiting for round-init)" in captured.err


def test_compete_command_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compete", "--server", "nowhere", "--instance", "x"]) == 2
    assert "server address 'nowhere' is not HOST:PORT" in capsys.readouterr().err
    assert main(["compete", "--server", "h:1", "--instance", "x", "--reply-timeout", "0"]) == 2
    assert "--reply-timeout must be positive" in capsys.readouterr().err
    # agent errors come before any connection (port 1 is never contacted)
    assert main(["compete", "--server", "127.0.0.1:1", "--instance", "x", "--local", "--agent", "nope"]) == 2
    assert "unknown agent 'nope'" in capsys.readouterr().err
    assert main(["compete", "--server", "127.0.0.1:1", "--instance", "x", "--local", "--agent", "random",
                 "--option", "depth=3"]) == 2
    assert "agent random: unknown option(s) depth; options are seed" in capsys.readouterr().err
    assert main(["compete", "--server", "127.0.0.1:1", "--instance", "x", "--local", "--agent", "arollout",
                 "--lookahead", "0"]) == 2
    assert "option lookahead: 0 is below the minimum 1" in capsys.readouterr().err


def test_compete_prints_the_totals_the_server_sent(capsys: pytest.CaptureFixture[str]) -> None:
    """Totals and rewards are printed as written, not rounded: 1979.7636376000012 stays, 1072.0 stays."""
    def script(conn: Connection) -> None:
        assert conn.receive() is not None
        conn.send(SESSION_INIT.replace("<num-rounds>3</num-rounds>", "<num-rounds>1</num-rounds>"))
        assert conn.receive() is not None
        conn.send(ROUND_INIT)
        for turn in TURNS:
            conn.send(turn)
            assert conn.receive() is not None
        conn.send(ROUND_END.replace("<round-reward>254.0</round-reward>", "<round-reward>1979.7636376000012"
                                    "</round-reward>").replace("<immediate-reward>", "<ignored>")
                  .replace("</immediate-reward>", "</ignored>"))
        conn.send(SESSION_END.replace("<total-reward>478.0</total-reward>", "<total-reward>1072.0</total-reward>"))

    server = ThreadedServer(script)
    host, port = server.address
    code = main(["compete", "--server", f"{host}:{port}", "--instance", "sysadmin_inst_mdp__1", "--agent", "noop",
                 "--local"])
    server.join()
    out = capsys.readouterr().out
    assert code == 0 and "round 1: reward 1979.7636376000012 in 40 turns" in out
    assert "session total: 1072.0 over 1 round (server total" in out


def test_compete_reports_a_session_the_time_limit_ended(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    def script(conn: Connection) -> None:
        opening(conn, 16)
        conn.send(CUT_ROUND_END)
        conn.send("<session-end><total-reward>152.0</total-reward><rounds-used>1</rounds-used></session-end>")

    server = ThreadedServer(script)
    host, port = server.address
    transcript = tmp_path / "cut.log"
    code = main(["compete", "--server", f"{host}:{port}", "--instance", "sysadmin_inst_mdp__1", "--agent", "noop",
                 "--local", "--transcript", str(transcript)])
    server.join()
    captured = capsys.readouterr()
    assert code == 0 and captured.err == ""
    assert "round 1: reward 152.0 in 16 turns (cut by the session time limit, time-left -44 ms)" in captured.out
    assert "session total: 152.0 over 1 round (server total" in captured.out
    assert "the server's time limit ended the session: round 1 cut short; rounds 2-3 not played" in captured.out
    assert load_recording(transcript)[-1].text.startswith("<session-end>")
