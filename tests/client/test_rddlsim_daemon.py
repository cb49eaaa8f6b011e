"""The daemon player: a session played through the planner daemon equals the same session played in process."""

from __future__ import annotations

from pathlib import Path

import pytest

from client.rddlsim import SessionInfo, play_session
from client.rddlsim_players import compile_task, daemon_player, local_player
from client.rddlsim_protocol import DeciderError
from tests.client.rddlsim_fakes import (
    Connection,
    PyRDDLGymServer,
    ThreadedServer,
    check_totals,
    server_messages,
)
from tests.server.helpers import free_port, start_daemon


def play(make_player, seed: int):  # type: ignore[no-untyped-def]
    server = PyRDDLGymServer("sysadmin", 1, seed=seed)
    actions: list[tuple[int, int, tuple[str, ...]]] = []
    result = play_session(("127.0.0.1", server.port), "sysadmin_inst_mdp__1", make_player, framing="newlines",
                          connect_timeout=60, reply_timeout=60,
                          on_turn=lambda r, t, state, true: actions.append((r, t, tuple(true))))
    server.join()
    check_totals(result, server)
    return result, actions


def test_daemon_player_equals_the_local_player(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path, "--agent", "noop", "--listen", endpoint, "--workers", "1"):
        def remote(info: SessionInfo):  # type: ignore[no-untyped-def]
            return daemon_player(info, endpoint=endpoint, agent="random", options={"seed": 4}, seed=10,
                                 client_name="pytest", timeout=20)

        by_daemon, daemon_actions = play(remote, seed=21)
    by_local, local_actions = play(lambda info: local_player(compile_task(info), "random", {"seed": 4}, seed=10),
                                   seed=21)
    assert daemon_actions == local_actions and len({a for _, _, a in local_actions}) > 3
    assert [r.reward for r in by_daemon.rounds] == [r.reward for r in by_local.rounds]
    assert by_daemon.total_reward == by_local.total_reward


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
