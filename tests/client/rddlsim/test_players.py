"""The bridge's players: state and action conversion of the in-process player, budgets, task resolution."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from client.daemon.session import PlannerError, PlannerSession
from client.rddlsim import players
from client.rddlsim.bridge import Player, SessionInfo, _state_dict
from client.rddlsim.players import (
    SAFETY_FRACTION,
    SAFETY_SECONDS,
    _Budget,
    compile_task,
    daemon_player,
    local_player,
    noop_player,
    resolve_task,
)
from client.rddlsim.protocol import ProtocolError, TaskText, Turn
from planner.agents import REGISTRY, Agent, Diagnostics, build_agent
from planner.agents.schedule import capped_weights, linear_weights
from planner.mdp import FactoredMDP
from planner.rddl import catalog, compile_files
from tests.agents.mdps import random_factored_mdp

ENUM_DATA = Path(__file__).resolve().parents[2] / "data" / "enum"


@pytest.fixture(scope="module")
def sysadmin() -> FactoredMDP:
    return catalog.load("sysadmin_inst_mdp__1")


def test_local_player_decides_like_the_agent_on_the_same_vector(sysadmin: FactoredMDP) -> None:
    """States go in by name, actions come out by name: the player equals the agent on the converted state."""
    mdp = sysadmin
    player = local_player(mdp, "arollout", {"lookahead": 3, "seed": 2}, seed=5)
    reference = build_agent("arollout", mdp, lookahead=3, seed=2)
    rng = np.random.default_rng(0)
    player.start_round(1, 0)
    reference.reset(5 + 1)
    chosen = set()
    for steps_left in range(40, 30, -1):
        vector = rng.integers(0, 2, mdp.n_states)
        pairs = list(zip(mdp.state_names, vector, strict=True))
        state = {name: bool(v) for name, v in reversed(pairs)}  # order must not matter
        answer = player.decide(state, steps_left, None)
        index = reference.act(vector, steps_left)
        assert answer == {name: bool(v) for name, v in zip(mdp.action_fluents, mdp.actions[index], strict=True)}
        chosen.add(index)
    assert len(chosen) > 1
    assert player.state_fluents == frozenset(mdp.state_names) and player.action_fluents == frozenset(mdp.action_fluents)
    assert player.horizon == mdp.horizon and player.max_nondef_actions == mdp.max_nondef_actions


def test_budget_shares_the_session_time_over_the_decisions_left() -> None:
    budget = _Budget(horizon=40, step_seconds=None)
    budget.rounds_after = 2
    usable = 90.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS
    assert budget.seconds(10, 90.0) == pytest.approx(usable / (10 + 2 * 40))
    assert budget.round_share(10, 90.0) == pytest.approx(10 * usable / (10 + 2 * 40))
    assert budget.seconds(10, None) is None and budget.seconds(10, -5.0) == 0.0 and budget.seconds(1, 1.0) == 0.0
    assert _Budget(horizon=40, step_seconds=0.25).seconds(10, 90.0) == 0.25


def test_budget_counts_the_session_time_itself_when_the_server_reports_none(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(players.time, "monotonic", lambda: now[0])
    budget = _Budget(horizon=40, step_seconds=None, session_seconds=1080.0)
    budget.rounds_after = 29
    now[0] += 80.0                                   # 80 s of the session spent
    usable = 1000.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS
    assert budget.seconds(40, None) == pytest.approx(usable / (30 * 40))
    assert budget.seconds(40, 500.0) == pytest.approx((500.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS) / 1200)
    budget.record(0.5, 0.4)
    budget.record(0.7, 0.6)
    assert budget.summary() == ("2 decisions median 0.500 s (min 0.400, max 0.600); per-step budget median 0.600 s "
                                "(min 0.500, max 0.700); time left at the last decision 500.0 s")


class FakePlannerSession:
    """Stands in for ``client.daemon.session.PlannerSession``: records the calls, answers reboot(c1)."""

    calls: list[tuple] = []

    def __init__(self, **kwargs: object) -> None:
        self.calls.append(("open", kwargs))
        self.planner_id = "fake"
        self.horizon = 40
        self.state_names: tuple[str, ...] = ("running(c1)", "running(c2)")
        self.cardinality: tuple[int, ...] = (2, 2)
        self.value_names: tuple[tuple[str, ...], ...] | None = ((), ())
        self.action_fluents = ("reboot(c1)", "reboot(c2)")
        self.schedule: tuple[float, ...] | None = None

    require_value_names = PlannerSession.require_value_names

    def start_episode(self, seed: int) -> None:
        self.calls.append(("start", seed))

    def act(self, step: int, state: object, steps_left: int, time_left: float | None) -> object:
        self.calls.append(("act", step, steps_left, time_left, np.asarray(state).tolist()))
        return type("Reply", (), {"action": {"reboot(c1)": True, "reboot(c2)": False}})()

    def close(self) -> None:
        self.calls.append(("close",))


class EnumSession(FakePlannerSession):
    """A task with a four-valued enum fluent and a boolean one."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(**kwargs)
        self.state_names = ("facing", "seen(@left)")
        self.cardinality = (4, 2)
        self.value_names = (("@north", "@east", "@south", "@west"), ())


def _enum_player(monkeypatch: pytest.MonkeyPatch, session: type[FakePlannerSession]) -> Player:
    import client.daemon.session

    monkeypatch.setattr(client.daemon.session, "PlannerSession", session)
    monkeypatch.setattr(FakePlannerSession, "calls", [])
    task = TaskText("domain d {}", "instance i {}")
    return daemon_player(SessionInfo("enum_inst", 1, 3, 9e5, task), endpoint="tcp/x:1", agent="vbp")


def test_daemon_player_sends_enum_values_by_index(monkeypatch: pytest.MonkeyPatch) -> None:
    player = _enum_player(monkeypatch, EnumSession)
    assert player.state_values == {"facing": ("@north", "@east", "@south", "@west")}
    player.start_round(1, 0)
    player.decide({"facing": "@south", "seen(@left)": True}, 6, None)
    player.decide({"facing": "@north", "seen(@left)": False}, 5, None)
    assert [call[4] for call in FakePlannerSession.calls if call[0] == "act"] == [[2, 1], [0, 0]]
    with pytest.raises(ProtocolError, match=r"state fluent facing has the value '@up', not one of @north, @east"):
        player.decide({"facing": "@up", "seen(@left)": False}, 4, None)
    with pytest.raises(ProtocolError, match=r"state fluent seen\(@left\) has the value '@left'; it is a boolean"):
        player.decide({"facing": "@east", "seen(@left)": "@left"}, 4, None)
    with pytest.raises(ProtocolError, match=r"the state has no value for state fluent seen\(@left\)"):
        player.decide({"facing": "@east"}, 4, None)


def test_daemon_player_refuses_enum_tasks_on_a_daemon_without_value_names(monkeypatch: pytest.MonkeyPatch) -> None:
    class OldDaemon(EnumSession):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**kwargs)
            self.value_names = None

    class Unnamed(EnumSession):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**kwargs)
            self.value_names = ((), ())

    with pytest.raises(PlannerError, match=r"planner fake does not send the value names .* upgrade the daemon"):
        _enum_player(monkeypatch, OldDaemon)
    assert [call[0] for call in FakePlannerSession.calls] == ["open", "close"]
    with pytest.raises(ValueError, match=r"enum_inst has multi-valued state variables without value names"):
        _enum_player(monkeypatch, Unnamed)
    assert [call[0] for call in FakePlannerSession.calls] == ["open", "close"]

    class OldBooleanDaemon(FakePlannerSession):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**kwargs)
            self.value_names = None

    player = _enum_player(monkeypatch, OldBooleanDaemon)    # a boolean task: an older daemon is fine
    player.decide({"running(c1)": True, "running(c2)": False}, 3, None)
    assert FakePlannerSession.calls[-1][4] == [1, 0] and player.state_values == {}


def test_daemon_player_sends_the_rounds_share_of_the_session_time(monkeypatch: pytest.MonkeyPatch) -> None:
    import client.daemon.session

    monkeypatch.setattr(client.daemon.session, "PlannerSession", FakePlannerSession)
    monkeypatch.setattr(FakePlannerSession, "calls", [])
    task = TaskText("domain d {}", "instance i {}")
    player = daemon_player(SessionInfo("sysadmin_inst_mdp__1", 1, 3, 9e5, task), endpoint="tcp/x:1", agent="vbp",
                           options={"lookahead": 4}, seed=7, client_name="me", timeout=3.0)
    player.start_round(2, 1)
    state = {"running(c1)": False, "running(c2)": True}
    assert player.decide(state, 40, 80.0) == {"reboot(c1)": True, "reboot(c2)": False}
    assert player.decide(state, 39, None) == {"reboot(c1)": True, "reboot(c2)": False}
    player.close()
    opened, start, first, second, closed = FakePlannerSession.calls
    assert opened == ("open", {"endpoint": "tcp/x:1", "domain_text": "domain d {}", "instance_text": "instance i {}",
                               "agent": "vbp", "options": {"lookahead": 4}, "step_seconds": None,
                               "client_name": "me", "timeout": 3.0})
    assert start == ("start", 9) and closed == ("close",)
    usable = 80.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS
    assert first == ("act", 0, 40, pytest.approx(usable * 40 / (40 + 40)), [0, 1])
    assert second == ("act", 1, 39, None, [0, 1])
    assert player.state_fluents == frozenset(("running(c1)", "running(c2)")) and player.horizon == 40


def test_daemon_player_counts_the_rounds_share_by_the_daemons_schedule(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the agent's schedule from the open reply, the round's share of the session time is its decisions' weight
    over the weight of every decision left, and the recorded per-step budget is the decision's weight's part."""
    import client.daemon.session

    weights = capped_weights(linear_weights(40), 1.5)

    class Scheduled(FakePlannerSession):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**kwargs)
            self.schedule = tuple(weights.tolist())

    monkeypatch.setattr(client.daemon.session, "PlannerSession", Scheduled)
    monkeypatch.setattr(FakePlannerSession, "calls", [])
    task = TaskText("domain d {}", "instance i {}")
    player = daemon_player(SessionInfo("sysadmin_inst_mdp__1", 1, 3, 9e5, task), endpoint="tcp/x:1", agent="thts")
    player.start_round(2, 1)
    state = {"running(c1)": False, "running(c2)": True}
    player.decide(state, 40, 80.0)
    player.decide(state, 10, 30.0)
    first, second = [call[3] for call in FakePlannerSession.calls if call[0] == "act"]
    usable = [t * (1 - SAFETY_FRACTION) - SAFETY_SECONDS for t in (80.0, 30.0)]
    assert first == pytest.approx(usable[0] * 40 / (40 + 40))       # a whole round against another: half
    assert second == pytest.approx(usable[1] * weights[:10].sum() / (weights[:10].sum() + 40))
    assert second < usable[1] * 10 / (10 + 40)                      # the round's last decisions weigh less
    budgets = sorted([usable[0] * weights[39] / 80, usable[1] * weights[9] / (weights[:10].sum() + 40)])
    assert f"per-step budget median {np.mean(budgets):.3f} s (min {budgets[0]:.3f}, max {budgets[1]:.3f})" \
        in player.summary()


class ProbeAgent(Agent):
    """Plays noop and records the deadline of every decision."""

    name = "probe"
    deadlines: list[float | None] = []

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        self.deadlines.append(deadline)
        return Diagnostics(action=0)


def test_local_player_passes_a_deadline_from_the_time_left(sysadmin: FactoredMDP,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(REGISTRY, "probe", f"{__name__}:ProbeAgent")
    monkeypatch.setattr(ProbeAgent, "deadlines", [])
    player = local_player(sysadmin, "probe")
    player.start_round(1, 1)  # one more round after this one
    state = {name: True for name in sysadmin.state_names}
    before = time.monotonic()
    player.decide(state, 40, 40.0)  # 40 s, less the safety margin, for 40 + 40 decisions
    after = time.monotonic()
    share = (40.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS) / 80
    player.decide(state, 40, None)
    fixed = local_player(sysadmin, "probe", step_seconds=0.5)
    fixed.decide(state, 40, None)
    first, unknown, explicit = ProbeAgent.deadlines
    assert before + share <= first <= after + share and unknown is None
    assert explicit is not None and explicit - time.monotonic() <= 0.5


def test_noop_player_and_task_resolution(sysadmin: FactoredMDP) -> None:
    assert noop_player().decide({}, 3, None) == {}
    info = SessionInfo("sysadmin_inst_mdp__1", 1, 3, None, None)
    task = resolve_task(info)  # the 2011 server sent no task: the shipped files
    files = catalog.find("sysadmin_inst_mdp__1")
    assert task == TaskText(files.domain_path.read_text(), files.instance_path.read_text())
    assert compile_task(info).state_names == sysadmin.state_names
    sent = SessionInfo("sysadmin_inst_mdp__1", 1, 3, None, task)
    assert resolve_task(sent) is task
    assert compile_task(sent).state_names == sysadmin.state_names
    with pytest.raises(LookupError, match="unknown instance 'nope_inst_mdp__1'"):
        resolve_task(SessionInfo("nope_inst_mdp__1", 1, 3, None, None))


def test_local_player_refuses_multi_valued_tasks_without_value_names() -> None:
    mdp = random_factored_mdp(np.random.default_rng(1), cardinality=(3, 2), n_actions=2, horizon=5)
    with pytest.raises(ValueError, match="has multi-valued state variables without value names; the competition "
                                         "bridge plays boolean and enum-valued tasks"):
        local_player(mdp, "noop")


def test_enum_values_cross_the_bridge_by_their_rddlsim_names() -> None:
    """rddlsim sends an enum-valued fluent as its value with the @ (``<fluent-value>@east</fluent-value>``): the
    bridge keeps the name, the local player turns it into the value index the agent plans with."""
    mdp = compile_files(ENUM_DATA / "compass_domain.rddl", ENUM_DATA / "compass_instance.rddl")
    player = local_player(mdp, "exact", seed=5)
    assert player.state_values == {"facing": ("@north", "@east", "@south", "@west"), "robot-at": ("@left", "@right"),
                                   "weather": ("@sunny", "@cloudy", "@rainy")}
    reference = build_agent("exact", mdp)
    player.start_round(1, 0)
    reference.reset(5 + 1)  # the player's round 1 seed (ties are broken at random)
    rng = np.random.default_rng(2)
    for steps_left in (6, 5, 4):
        vector = rng.integers(0, mdp.cardinality)
        raw = {name: mdp.value_name(i, int(v)) for i, (name, v) in enumerate(zip(mdp.state_names, vector,
                                                                                 strict=True))}
        turn = Turn(turn_num=1, time_left_ms=None, immediate_reward=None, fluents=raw, observed=True)
        state = _state_dict(turn, player, "turn 1")
        assert state["facing"] == raw["facing"] and state["seen(@left)"] is (raw["seen(@left)"] == "true")
        index = reference.act(vector, steps_left)
        assert player.decide(state, steps_left, None) == {
            name: bool(v) for name, v in zip(mdp.action_fluents, mdp.actions[index], strict=True)}
    bad = Turn(turn_num=1, time_left_ms=None, immediate_reward=None, fluents={**raw, "facing": "@up"}, observed=True)
    with pytest.raises(ProtocolError, match=r"state fluent facing has the value '@up', not one of @north, @east"):
        _state_dict(bad, player, "turn 1")
