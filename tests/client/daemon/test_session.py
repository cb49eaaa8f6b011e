"""PlannerSession against a real daemon on loopback: the API the rddlsim bridge and the evaluator build on."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from client.daemon.session import (
    ActReply,
    PlannerError,
    PlannerSession,
    PlannerUnavailable,
    _schedule,
    _value_names,
    discover_planners,
)
from planner.agents import build_agent
from planner.agents.schedule import linear_weights
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator
from server import protocol as P
from tests.server.fake_agents import AGENTS
from tests.server.helpers import boolean_mdp, free_port, start_daemon, wait_for_planners, write_config


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, FactoredMDP]]:
    tmp = tmp_path_factory.mktemp("session")
    mdp = boolean_mdp(seed=8, n=5, n_actions=4, horizon=10)
    mdp.save(tmp / "mdp.npz")
    config = write_config(tmp / "d.json5", {"plugins": {"ippc": {"agents": AGENTS}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp, "--config", str(config), "--agent", "random", "--listen", endpoint, "--planner-id",
                      "sess", "--mdp", str(tmp / "mdp.npz")):
        yield endpoint, mdp


@pytest.mark.parametrize("names", [[["@x", "@y", "@z"]], [["@x", "@y"], []], [[1, 2, 3], []], "ab"])
def test_malformed_value_names_in_an_open_reply_are_a_planner_error(names: object) -> None:
    opened = P.OpenedReply("s", "t", "p", "i", ["a", "b"], [3, 2], ["f"], 5, "noop", {}, names)  # type: ignore[arg-type]
    with pytest.raises(PlannerError, match="planner p sent malformed value_names in its open reply"):
        _value_names(opened, "p")


@pytest.mark.parametrize("weights", [[1.0] * 4, [1.0, 0.0, 1.0, 1.0, 1.0], [1.0, 2.0, True, 1.0, 1.0], "abcde"])
def test_malformed_schedules_in_an_open_reply_are_a_planner_error(weights: object) -> None:
    opened = P.OpenedReply("s", "t", "p", "i", ["a"], [2], ["f"], 5, "noop", {}, [[]], weights)  # type: ignore[arg-type]
    with pytest.raises(PlannerError, match="planner p sent a malformed schedule in its open reply"):
        _schedule(opened, "p")


def test_the_session_learns_the_agents_schedule_from_the_daemon(daemon: tuple[str, FactoredMDP]) -> None:
    endpoint, mdp = daemon
    assert wait_for_planners(endpoint, ["sess"]) == ["sess"]
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="scheduled") as s:
        assert s.schedule == pytest.approx(tuple(linear_weights(mdp.horizon)))
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="random") as s:
        assert s.schedule is None


def test_session_api(daemon: tuple[str, FactoredMDP]) -> None:
    endpoint, mdp = daemon
    assert wait_for_planners(endpoint, ["sess"]) == ["sess"]
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="random", options={"seed": 2}) as s:
        assert isinstance(s.session_id, str) and s.planner_id == "sess"
        assert s.state_names == mdp.state_names and s.action_fluents == mdp.action_fluents
        assert s.horizon == mdp.horizon and s.cardinality == (2,) * mdp.n_states
        assert s.value_names == ((),) * mdp.n_states and s.require_value_names() == s.value_names
        assert s.agent == "random" and s.options == {"seed": 2}
        s.start_episode(seed=4)
        reference = build_agent("random", mdp, seed=2)
        reference.reset(4)
        state = mdp.init_state
        forms = [dict(zip(mdp.state_names, map(bool, state), strict=True)), list(map(int, state)), np.asarray(state)]
        for t, form in enumerate(forms):
            reply = s.act(t, form, mdp.horizon - t, time_left=100.0)
            assert isinstance(reply, ActReply)
            assert reply.action_index == reference.act(state, mdp.horizon - t)
            row = mdp.actions[reply.action_index]
            assert reply.action == dict(zip(mdp.action_fluents, map(bool, row), strict=True))
            assert reply.decision_seconds >= 0 and "iterations" in reply.diagnostics
        s.start_episode(seed=4, step=7)             # resuming an episode: the next step is 7
        with pytest.raises(PlannerError, match="step 0 is out of order: .* expects step 7"):
            s.act(0, forms[1], 3)
        assert s.act(7, forms[1], 3).action_index in range(mdp.n_actions)
    with pytest.raises(PlannerUnavailable, match="closed"):
        s.act(8, forms[1], 2)
    s.close()                                      # idempotent


def test_error_replies_carry_the_daemons_message(daemon: tuple[str, FactoredMDP]) -> None:
    endpoint, mdp = daemon
    with pytest.raises(PlannerError, match="unknown instance 'sysadmin_inst_mdp__99'") as info:
        PlannerSession(endpoint=endpoint, instance="sysadmin_inst_mdp__99", agent="noop", timeout=5)
    assert info.value.field == "instance"
    with pytest.raises(PlannerError, match="unknown option.*horizon") as info:
        PlannerSession(endpoint=endpoint, instance=mdp.name, agent="noop", options={"horizon": 3}, timeout=5)
    assert info.value.field == "options"
    with pytest.raises(PlannerUnavailable, match="no answer from planner elsewhere"):
        PlannerSession(endpoint=endpoint, instance=mdp.name, planner_id="elsewhere", timeout=5)
    with pytest.raises(ValueError, match="timeout must be positive"):
        PlannerSession(endpoint=endpoint, instance=mdp.name, timeout=0)


def test_a_daemon_slower_than_the_client_timeout_is_unavailable(daemon: tuple[str, FactoredMDP]) -> None:
    endpoint, mdp = daemon
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="sleepy", options={"sleep": 2.5},
                        timeout=1.0) as s:
        start = time.monotonic()
        with pytest.raises(PlannerUnavailable, match="did not answer act within 1 s"):
            s.act(0, mdp.init_state, 3)
        assert time.monotonic() - start < 1.0 + 2.0


def test_rddl_texts_and_names_share_one_compilation(daemon: tuple[str, FactoredMDP]) -> None:
    endpoint, _ = daemon
    files = catalog.find("sysadmin_inst_mdp__1")
    texts = {"domain_text": files.domain_path.read_text(), "instance_text": files.instance_path.read_text()}
    local = catalog.load("sysadmin_inst_mdp__1")
    sessions: list[PlannerSession] = []
    try:
        for _ in range(29):
            sessions.append(PlannerSession(endpoint=endpoint, instance="sysadmin_inst_mdp__1", agent="noop",
                                           timeout=60))
        sessions.append(PlannerSession(endpoint=endpoint, agent="noop", timeout=60, **texts))
        assert all(s.state_names == local.state_names and s.horizon == local.horizon for s in sessions)
        assert sessions[0].status()["compiles"] == 1       # 30 sessions, one compilation
        sim = Simulator(local, 0)
        reply = sessions[-1].act(0, sim.reset(), local.horizon)
        assert reply.action_index == 0 and not any(reply.action.values())
    finally:
        for s in sessions:
            s.close()
    with pytest.raises(PlannerError, match="cannot compile the instance") as info:
        PlannerSession(endpoint=endpoint, agent="noop", timeout=30, domain_text="domain broken {",
                       instance_text="instance x {}")
    assert info.value.field == "instance_text"


def test_no_daemon_and_no_planner(tmp_path: Path) -> None:
    port = free_port()
    start = time.monotonic()
    with pytest.raises(PlannerUnavailable, match="cannot connect"):
        discover_planners(f"tcp/127.0.0.1:{port}", timeout=1.0)
    assert time.monotonic() - start < 1.0 + 5.0
    # a Zenoh peer that is not a planner: the client connects, but no planner is alive behind it
    from tests.server.helpers import start_router

    with start_router(tmp_path, f"tcp/127.0.0.1:{port}"):
        with pytest.raises(PlannerUnavailable, match="no planner daemon is alive behind"):
            PlannerSession(endpoint=f"tcp/127.0.0.1:{port}", instance="x", timeout=1.0)

