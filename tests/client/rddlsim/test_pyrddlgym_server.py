"""Full sessions against pyRDDLGym's ``RDDLSimServer`` on loopback: the bridge's totals equal the server's."""

from __future__ import annotations

import numpy as np
import pytest

from client.rddlsim.bridge import Player, SessionInfo, play_session
from client.rddlsim.players import local_player, noop_player
from planner.rddl.naming import from_pyrddlgym_name, pyrddlgym_name
from tests.client.rddlsim.fakes import DOMAINS, ROUNDS, PyRDDLGymServer, check_totals


def test_noop_session_totals_equal_the_servers() -> None:
    server = PyRDDLGymServer("sysadmin", 1)
    result = play_session(("127.0.0.1", server.port), "sysadmin_inst_mdp__1", noop_player, framing="newlines",
                          connect_timeout=60, reply_timeout=60)
    server.join()
    check_totals(result, server)
    assert server.server.client == "ippc" and server.actions() == [[{}] * 39] * ROUNDS


def test_scripted_reboots_reach_the_server_with_auto_framing() -> None:
    server = PyRDDLGymServer("sysadmin", 2)
    rng = np.random.default_rng(5)
    sent: list[list[str]] = [[] for _ in range(ROUNDS)]
    steps: list[int] = []

    def make_player(info: SessionInfo) -> Player:
        assert info.task is not None and "instance sysadmin_inst_mdp__2" in info.task.instance_text
        names = sorted(f"reboot(c{i})" for i in range(1, 11))

        def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
            assert time_left is None  # pyRDDLGym's constant time-left is not passed on
            steps.append(steps_left)
            down = [f"reboot({name[8:-1]})" for name in state if not state[name]]
            choice = str(rng.choice(down)) if down and rng.random() < 0.7 else None
            return {name: name == choice for name in names}

        return Player(decide=decide, horizon=40, action_fluents=frozenset(names), max_nondef_actions=1)

    def on_turn(round_num: int, turn: int, state: dict[str, bool], actions: list[str]) -> None:
        sent[round_num - 1].append(actions)

    result = play_session(("127.0.0.1", server.port), "sysadmin_inst_mdp__2", make_player, framing="auto",
                          connect_timeout=60, reply_timeout=60, probe_seconds=5, on_turn=on_turn)
    server.join()
    check_totals(result, server)
    server_actions = [[sorted(from_pyrddlgym_name(k) for k in step) for step in log]
                      for log in server.actions()]
    assert server_actions == sent and any(any(step) for step in sent[0])
    assert steps == [39 - t for _ in range(ROUNDS) for t in range(39)]


@pytest.mark.parametrize("domain", sorted(p.name for p in DOMAINS.iterdir() if p.is_dir()))
def test_local_agent_sessions_and_the_compiled_rewards_match_the_server(domain: str) -> None:
    """Every domain: our names for state and action fluents are the server's, and so is R(s, a) at every step."""
    from planner.rddl import compile_text

    server = PyRDDLGymServer(domain, 1, rounds=2)
    mdps = []

    def make_player(info: SessionInfo) -> Player:
        assert info.task is not None
        mdps.append(compile_text(info.task.domain_text, info.task.instance_text))
        return local_player(mdps[0], "random", {"seed": 3})

    result = play_session(("127.0.0.1", server.port), f"{domain}_inst_mdp__1", make_player, framing="newlines",
                          connect_timeout=60, reply_timeout=60)
    server.join()
    mdp = mdps[0]
    check_totals(result, server, rounds=2, horizon=mdp.horizon)
    chosen_any = set()
    for log in server.server.logs:
        for step in log[:-1]:
            state = np.array([int(step["state"][pyrddlgym_name(n)]) for n in mdp.state_names])
            assert len(step["state"]) == mdp.n_states
            chosen = {from_pyrddlgym_name(k) for k in step["actions"]}
            row = np.array([f in chosen for f in mdp.action_fluents])
            index = int(np.flatnonzero((mdp.actions == row).all(axis=1))[0])
            chosen_any.add(index)
            assert mdp.reward(state, index) == pytest.approx(step["reward"])
    assert len(chosen_any) > 1


def test_the_pyrddlgym_dialect_reads_enum_values_and_arguments_without_their_at_sign() -> None:
    from client.rddlsim.bridge import _state_dict
    from client.rddlsim.protocol import ProtocolError, Turn

    player = Player(decide=lambda state, steps_left, time_left: {},
                    state_fluents=frozenset({"facing", "seen(@left)", "seen(@right)"}),
                    state_values={"facing": ("@north", "@east")})
    turn = Turn(1, None, None, {"facing": "east", "seen(left)": "true", "seen(right)": "false"}, True)
    assert _state_dict(turn, player, "t", "pyrddlgym") == {"facing": "@east", "seen(@left)": True,
                                                           "seen(@right)": False}
    with pytest.raises(ProtocolError, match="the value 'east'"):  # rddlsim writes the '@'; nothing is guessed
        _state_dict(turn, player, "t", "rddlsim")
