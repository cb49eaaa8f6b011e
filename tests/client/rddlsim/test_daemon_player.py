"""The daemon player: a session played through the planner daemon equals the same session played in process."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator

import pytest

from client.commands.cli import main
from client.rddlsim.bridge import Player, SessionInfo, SessionResult, play_session
from client.rddlsim.players import compile_task, daemon_player, local_player
from client.rddlsim.protocol import DeciderError
from tests.client.rddlsim.fakes import (
    Connection,
    PyRDDLGymServer,
    ThreadedServer,
    check_totals,
    server_messages,
)
from tests.server.helpers import free_port, start_daemon

Step = tuple[int, int, tuple[str, ...]]


def play(make_player: Callable[[SessionInfo], Player], seed: int) -> tuple[SessionResult, list[Step]]:
    """A 3-round session on sysadmin 1 against pyRDDLGym's server; returns the result and every action sent."""
    server = PyRDDLGymServer("sysadmin", 1, seed=seed)
    actions: list[Step] = []
    result = play_session(("127.0.0.1", server.port), "sysadmin_inst_mdp__1", make_player, framing="newlines",
                          connect_timeout=60, reply_timeout=60,
                          on_turn=lambda r, t, state, true: actions.append((r, t, tuple(true))))
    server.join()
    check_totals(result, server)
    return result, actions


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A planner daemon (default agent random) listening on a free loopback port."""
    where = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path_factory.mktemp("daemon"), "--agent", "random", "--listen", where, "--workers", "1"):
        yield where


def test_daemon_player_equals_the_local_player(endpoint: str) -> None:
    def remote(info: SessionInfo) -> Player:
        return daemon_player(info, endpoint=endpoint, agent="random", options={"seed": 4}, seed=10,
                             client_name="pytest", timeout=20)

    by_daemon, daemon_actions = play(remote, seed=21)
    by_local, local_actions = play(lambda info: local_player(compile_task(info), "random", {"seed": 4}, seed=10),
                                   seed=21)
    assert daemon_actions == local_actions and len({a for _, _, a in local_actions}) > 3
    assert [r.reward for r in by_daemon.rounds] == [r.reward for r in by_local.rounds]
    assert by_daemon.total_reward == by_local.total_reward


def test_compete_command_plays_through_the_daemon_by_default(endpoint: str,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    server = PyRDDLGymServer("sysadmin", 1, seed=3)
    code = main(["compete", "--server", f"127.0.0.1:{server.port}", "--instance", "sysadmin_inst_mdp__1",
                 "--framing", "newlines", "--endpoint", endpoint, "--connect-timeout", "60"])
    server.join()
    out = capsys.readouterr().out
    assert code == 0 and len(server.actions()) == 3
    assert any(step for log in server.actions() for step in log)  # the daemon's random agent, not noop
    assert f"session total: {server.server.total_reward} over 3 rounds (server total" in out  # as the server wrote it


def test_no_daemon_is_a_clear_error_after_session_init() -> None:
    def script(conn: Connection) -> None:
        assert conn.receive() is not None
        conn.send(server_messages("noop_sysadmin1_3rounds.log")[0])
        assert conn.receive() is None  # the client gives up and closes

    server = ThreadedServer(script)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(DeciderError, match=r"(?s)setting up the player failed: PlannerUnavailable: .*is 'ippc serve' "
                                           r"running there\?.*\(after session-init\)"):
        play_session(server.address, "sysadmin_inst_mdp__1",
                     lambda info: daemon_player(info, endpoint=endpoint, agent="random", timeout=1.0),
                     reply_timeout=10)
    server.join()


def test_compete_checks_for_a_daemon_before_the_session_request(capsys: pytest.CaptureFixture[str]) -> None:
    """The competition session is not burnt: with no daemon at the endpoint, the server is never contacted."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with socket.create_server(("127.0.0.1", 0)) as competition:
        port = competition.getsockname()[1]
        code = main(["compete", "--server", f"127.0.0.1:{port}", "--instance", "sysadmin_inst_mdp__1", "--endpoint",
                     endpoint, "--agent", "random", "--connect-timeout", "1"])
        competition.setblocking(False)
        with pytest.raises(BlockingIOError):
            competition.accept()  # nobody connected
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"ippc: error: cannot connect to a planner daemon or router at {endpoint}")
