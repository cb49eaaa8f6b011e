"""Request handling without Zenoh: PlannerCore over a real spawn worker pool."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planner.agents import build_agent
from planner.agents.schedule import linear_weights
from planner.mdp import FactoredMDP
from planner.simulator import Simulator, run_episode
from server import protocol as P
from server.compiler import CompileService
from server.config import DaemonSettings
from server.core import JsonLog, PlannerCore
from server.errors import RequestError
from server.pool import WorkerPool
from tests.server.fake_agents import AGENTS


class Harness:
    """A PlannerCore whose log goes to a string buffer; ``call`` sends a dict and returns the decoded reply, with the
    token of the session it names (unless the body gives one)."""

    def __init__(self, pool: WorkerPool, mdp_file: Path, compiler: CompileService | None = None,
                 **settings: Any) -> None:
        self.stream = io.StringIO()
        cfg = DaemonSettings(planner_id="core", agent="random", mdp_files=(str(mdp_file),), agents=AGENTS,
                             workers=len(pool.workers), **settings)
        self.core = PlannerCore(cfg, pool, JsonLog(self.stream), compiler)
        self.mdp = FactoredMDP.load(mdp_file)
        self.tokens: dict[str, str] = {}

    def call(self, **body: Any) -> P.Reply:
        if isinstance(body.get("session"), str) and body["session"] in self.tokens:
            body.setdefault("token", self.tokens[body["session"]])
        reply = P.decode_reply(self.core.handle(json.dumps({"schema": P.SCHEMA, **body}).encode()))
        if isinstance(reply, P.OpenedReply):
            self.tokens[reply.session] = reply.token
        return reply

    def open(self, **body: Any) -> P.OpenedReply:
        reply = self.call(type="open", instance=self.mdp.name, **body)
        assert isinstance(reply, P.OpenedReply), reply
        return reply

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in map(json.loads, self.stream.getvalue().splitlines()) if e["event"] == kind]

    def close_all(self) -> None:
        for sid in list(self.core._sessions):
            self.call(type="close", session=sid)
        self.core.close()


@pytest.fixture()
def harness(pool: WorkerPool, mdp_file: Path) -> Iterator[Harness]:
    h = Harness(pool, mdp_file)
    yield h
    h.close_all()


def play_through_core(h: Harness, sid: str, seed: int) -> tuple[list[int], float]:
    sim = Simulator(h.mdp, seed)
    state = sim.reset()
    assert isinstance(h.call(type="reset", session=sid, seed=seed), P.OkReply)
    actions, total = [], 0.0
    for t in range(h.mdp.horizon):
        named = {name: bool(v) for name, v in zip(h.mdp.state_names, state, strict=True)}
        reply = h.call(type="act", session=sid, step=t, state=named, steps_left=h.mdp.horizon - t)
        assert isinstance(reply, P.ActionReply), reply
        assert reply.action == P.action_mapping(h.mdp.action_fluents, h.mdp.actions[reply.action_index])
        actions.append(reply.action_index)
        state, reward = sim.step(state, reply.action_index, t)
        total += reward
    return actions, total


def test_episode_equals_in_process_run(harness: Harness) -> None:
    opened = harness.open(options={"seed": 5})
    assert opened.state_names == list(harness.mdp.state_names) and opened.horizon == harness.mdp.horizon
    assert opened.agent == "random" and opened.options == {"seed": 5}
    for seed in (0, 11):
        actions, total = play_through_core(harness, opened.session, seed)
        reference = run_episode(harness.mdp, build_agent("random", harness.mdp, seed=5), seed)
        assert actions == reference.actions.tolist()
        assert total == pytest.approx(reference.total)
    assert len(set(actions)) > 1       # the random agent really chose (the test would not see a seeding bug)
    decisions = harness.events("decision")
    assert len(decisions) == 2 * harness.mdp.horizon
    assert {"session", "step", "action", "seconds", "value", "iterations", "fallback"} <= set(decisions[0])


def test_errors_name_session_step_and_fluents(harness: Harness) -> None:
    sid = harness.open().session
    state = [0] * harness.mdp.n_states
    cases = [
        ({"type": "act", "session": "nope", "token": "t", "step": 0, "state": state, "steps_left": 3},
         "unknown session 'nope'",
         "session"),
        ({"type": "act", "session": sid, "step": 4, "state": state, "steps_left": 3},
         "step 4 is out of order: session .* expects step 0", "step"),
        ({"type": "act", "session": sid, "step": 0, "state": {"x0": True}, "steps_left": 3},
         "missing state fluent", "state"),
        ({"type": "act", "session": sid, "step": 0, "state": {**dict.fromkeys(harness.mdp.state_names, False),
                                                              "x0": "yes"}, "steps_left": 3},
         "x0 must be a boolean, got 'yes'", "state.x0"),
        ({"type": "open", "instance": "no_such_inst_mdp__1"}, "unknown instance 'no_such_inst_mdp__1'", "instance"),
        ({"type": "open", "instance": harness.mdp.name, "agent": "nobody"}, "unknown agent 'nobody'", "agent"),
        ({"type": "open", "instance": harness.mdp.name, "options": {"lookahed": 3}}, "unknown option.*lookahed",
         "options"),
        ({"type": "open", "instance": harness.mdp.name, "agent": "sleepy", "options": {"sleep": -1}},
         "below the minimum", "options"),
    ]
    for body, match, field in cases:
        reply = harness.call(**body)
        assert isinstance(reply, P.ErrorReply), body
        assert reply.field == field, reply
        assert __import__("re").search(match, reply.message), reply.message
    # after all that, the session still plays
    reply = harness.call(type="act", session=sid, step=0, state=state, steps_left=3)
    assert isinstance(reply, P.ActionReply) and reply.step == 0


def test_sessions_spread_over_workers_and_keep_their_agent(pool: WorkerPool, mdp_file: Path) -> None:
    harness = Harness(pool, mdp_file, client_workers=2)            # one client may use both workers
    opened = [harness.open(options={"seed": k}) for k in range(4)]
    workers = [harness.core._sessions[o.session].worker.index for o in opened]
    assert workers == [0, 1, 0, 1]
    # interleaved episodes each equal their own in-process run: agents keep their own generator state
    sims = {o.session: (Simulator(harness.mdp, 3), harness.mdp.init_state.copy(), []) for o in opened}
    for o in opened:
        harness.call(type="reset", session=o.session, seed=3)
    for t in range(harness.mdp.horizon):
        for o in opened:
            sim, state, actions = sims[o.session]
            reply = harness.call(type="act", session=o.session, step=t, state=state.tolist(),
                                 steps_left=harness.mdp.horizon - t)
            actions.append(reply.action_index)
            nxt, _ = sim.step(state, reply.action_index, t)
            sims[o.session] = (sim, nxt, actions)
    for k, o in enumerate(opened):
        reference = run_episode(harness.mdp, build_agent("random", harness.mdp, seed=k), 3)
        assert sims[o.session][2] == reference.actions.tolist()
    harness.close_all()


def test_a_failing_planner_is_a_failed_decision_logged_with_its_traceback(harness: Harness) -> None:
    state = [0] * harness.mdp.n_states
    failing = harness.open(agent="failing").session
    first = harness.call(type="act", session=failing, step=0, state=state, steps_left=3)   # 3 % 2 != 0: plans
    second = harness.call(type="act", session=failing, step=1, state=state, steps_left=2)  # raises
    assert isinstance(first, P.ActionReply) and first.action_index == 1 and "fallback" not in first.diagnostics
    # never a noop in the planner's name: an error reply whose reason says the planner failed
    assert isinstance(second, P.ErrorReply) and second.reason == "planner"
    assert "planner failing failed at step 1" in second.message
    assert "ZeroDivisionError: planned badly on purpose" in second.message
    logged = harness.events("decision_failed")
    assert len(logged) == 1 and logged[0]["step"] == 1
    assert 'raise ZeroDivisionError("planned badly on purpose")' in logged[0]["traceback"]
    assert not [e for e in harness.events("decision") if e["step"] == 1]
    again = harness.call(type="act", session=failing, step=1, state=state, steps_left=3)   # the step is not used up
    assert isinstance(again, P.ActionReply) and again.action_index == 1


def test_an_overrunning_planner_yields_noop_marked_as_an_overrun(harness: Harness) -> None:
    state = [0] * harness.mdp.n_states

    sleepy = harness.open(agent="sleepy", options={"sleep": 1.5}, step_seconds=0.2).session
    worker = harness.core._sessions[sleepy].worker
    late = harness.call(type="act", session=sleepy, step=0, state=state, steps_left=5)
    # the sleepy planner would have played action 1: noop means the daemon answered before it finished
    assert isinstance(late, P.ActionReply) and late.action_index == 0
    assert late.diagnostics["fallback"].startswith("overrun: no decision within 0.700 s")
    logged = [e for e in harness.events("decision") if e["session"] == sleepy]
    assert logged and logged[0]["fallback"].startswith("overrun")
    harness.call(type="close", session=sleepy)
    worker.submit("drop", "-").result(timeout=10)     # let the late decision finish before the next test


def test_deadline_comes_from_time_left_or_step_budget(harness: Harness) -> None:
    state = [0] * harness.mdp.n_states
    sid = harness.open(agent="deadline").session
    none = harness.call(type="act", session=sid, step=0, state=state, steps_left=4)
    timed = harness.call(type="act", session=sid, step=1, state=state, steps_left=4, time_left=8.0)
    # a request without a budget gets the daemon's longest decision, max_step_seconds, as deadline
    assert 0 < none.diagnostics["value"] <= harness.core.settings.max_step_seconds
    # 8 s for 4 steps with a 10% margin: 1.8 s from arrival, minus the time it took to reach the worker
    assert 0 < timed.diagnostics["value"] <= 1.8
    budget = harness.open(agent="deadline", step_seconds=0.5).session
    both = harness.call(type="act", session=budget, step=0, state=state, steps_left=4, time_left=8.0)
    assert 0 < both.diagnostics["value"] <= 0.5


def test_a_scheduled_agents_share_of_time_left_follows_its_weights(harness: Harness) -> None:
    """The worker reports the agent's schedule at open; the daemon sends it in the open reply and gives each decision
    its weight's share of time_left (the flat agent's 1 / steps_left is unchanged)."""
    state = [0] * harness.mdp.n_states
    horizon, margin = harness.mdp.horizon, harness.core.settings.margin
    weights = linear_weights(horizon)
    opened = harness.open(agent="scheduled")
    assert opened.schedule == pytest.approx(weights.tolist())
    assert harness.open(agent="deadline").schedule is None
    for step, steps_left in enumerate((horizon, 2)):
        reply = harness.call(type="act", session=opened.session, step=step, state=state, steps_left=steps_left,
                             time_left=8.0)
        assert isinstance(reply, P.ActionReply)
    logged = [e["budget"] for e in harness.events("decision") if e["session"] == opened.session]
    assert logged == pytest.approx([8.0 * weights[horizon - 1] / weights.sum() * (1 - margin),
                                    8.0 * weights[1] / weights[:2].sum() * (1 - margin)])
    assert logged[0] > 8.0 / horizon * (1 - margin) and logged[1] > 8.0 / 2 * (1 - margin)   # front-loaded


def test_worker_death_is_a_failed_decision_and_the_session_survives(harness: Harness) -> None:
    state = [0] * harness.mdp.n_states
    sid = harness.open(agent="crash").session
    reply = harness.call(type="act", session=sid, step=0, state=state, steps_left=3)
    assert isinstance(reply, P.ErrorReply) and reply.reason == "planner" and "exited" in reply.message
    other = harness.open().session               # the pool still serves new sessions
    assert isinstance(harness.call(type="act", session=other, step=0, state=state, steps_left=3), P.ActionReply)
    again = harness.call(type="act", session=sid, step=0, state=state, steps_left=2)
    assert isinstance(again, P.ErrorReply) and again.reason == "planner"
    assert harness.events("reopen")


def test_idle_sessions_expire_and_max_sessions_is_enforced(pool: WorkerPool, mdp_file: Path) -> None:
    h = Harness(pool, mdp_file, session_ttl=60.0, max_sessions=2)
    try:
        a, b = h.open().session, h.open().session
        full = h.call(type="open", instance=h.mdp.name)
        assert isinstance(full, P.ErrorReply) and "already has 2 sessions (max_sessions 2)" in full.message
        assert h.core.expire_idle(time.monotonic()) == []
        assert sorted(h.core.expire_idle(time.monotonic() + 61.0)) == sorted([a, b])
        gone = h.call(type="act", session=a, step=0, state=[0] * h.mdp.n_states, steps_left=1)
        assert isinstance(gone, P.ErrorReply) and "unknown session" in gone.message
        assert len(h.events("expire")) == 2
    finally:
        h.close_all()


def test_shutting_down_refuses_new_work(harness: Harness) -> None:
    harness.core.accepting = False
    reply = harness.call(type="status")
    assert isinstance(reply, P.ErrorReply) and "shutting down" in reply.message
    harness.core.accepting = True


def test_multi_valued_state_in_list_form(pool: WorkerPool, tmp_path: Path) -> None:
    from tests.agents.mdps import random_factored_mdp

    mdp = random_factored_mdp(np.random.default_rng(4), cardinality=(3, 2, 4), n_actions=3, horizon=5)
    mdp.save(tmp_path / "multi.npz")
    h = Harness(pool, tmp_path / "multi.npz")
    try:
        opened = h.open()
        assert opened.value_names == [[], [], []]       # no names: one empty list per variable
        sid = opened.session
        ok = h.call(type="act", session=sid, step=0, state=[2, 1, 3], steps_left=5)
        assert isinstance(ok, P.ActionReply)
        bad = h.call(type="act", session=sid, step=1, state=[2, 1, 4], steps_left=4)
        assert isinstance(bad, P.ErrorReply) and "state value 4 of x2 (position 2) is outside 0..3" in bad.message
    finally:
        h.close_all()


def test_the_open_reply_names_the_values_of_enum_valued_state_variables(pool: WorkerPool, tmp_path: Path) -> None:
    from planner.rddl import compile_files

    enum = Path(__file__).resolve().parents[1] / "data" / "enum"
    mdp = compile_files(enum / "compass_domain.rddl", enum / "compass_instance.rddl")
    mdp.save(tmp_path / "compass.npz")
    h = Harness(pool, tmp_path / "compass.npz")
    try:
        opened = h.open()
        assert opened.value_names == [list(names) for names in mdp.value_names]
        assert opened.value_names[opened.state_names.index("facing")] == ["@north", "@east", "@south", "@west"]
        assert opened.value_names[opened.state_names.index("seen(@left)")] == []
    finally:
        h.close_all()


def test_a_worker_skips_requests_the_daemon_already_abandoned(harness: Harness) -> None:
    sid = harness.open().session
    worker = harness.core._sessions[sid].worker
    state = [0] * harness.mdp.n_states
    stale = worker.submit("act", sid, state, 3, None, time.monotonic() - 1.0)
    with pytest.raises(RuntimeError, match="TimeoutError: request was abandoned by the daemon"):
        stale.result(timeout=10)
    fresh = worker.submit("act", sid, state, 3, None, time.monotonic() + 60.0)
    action, diagnostics, cpu = fresh.result(timeout=10)
    assert 0 <= action < harness.mdp.n_actions and diagnostics["action"] == action and cpu >= 0


def test_a_stuck_worker_is_killed_and_restarted(mdp_file: Path) -> None:
    own = WorkerPool(1, AGENTS)
    own.workers[0].submit("held").result(timeout=60)       # started: the 1 s limit is for the stuck decision
    h = Harness(own, mdp_file, max_step_seconds=1.0)
    try:
        state = [0] * h.mdp.n_states
        stuck = h.open(agent="sleepy", options={"sleep": 60.0}).session
        first_generation = own.workers[0].generation
        reply = h.call(type="act", session=stuck, step=0, state=state, steps_left=3)
        assert isinstance(reply, P.ActionReply) and reply.action_index == 0
        assert "worker 0 was stuck for" in reply.diagnostics["fallback"]
        assert h.events("worker_killed")
        h.call(type="close", session=stuck)
        own.workers[0].ensure_alive()
        own.workers[0].submit("held").result(timeout=60)    # the fresh process has started
        fine = h.open().session                      # and serves the next session
        assert own.workers[0].generation == first_generation + 1
        ok = h.call(type="act", session=fine, step=0, state=state, steps_left=3)
        assert isinstance(ok, P.ActionReply) and "fallback" not in ok.diagnostics
    finally:
        h.close_all()
        own.stop(timeout=5.0)


def test_random_requests_never_cause_an_internal_error(pool: WorkerPool, mdp_file: Path) -> None:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    h = Harness(pool, mdp_file)
    sid = h.open().session
    names = list(h.mdp.state_names)
    scalars = st.none() | st.booleans() | st.integers(-3, 5) | st.floats(-1, 100) | st.text(max_size=4)
    states = st.one_of(st.dictionaries(st.sampled_from(names + ["zz"]), scalars, max_size=7),
                       st.lists(st.integers(-1, 3), max_size=7), scalars)
    bodies = st.fixed_dictionaries({
        "type": st.sampled_from(["open", "act", "reset", "close", "status", "x"]),
    }, optional={
        "session": st.sampled_from([sid, "nope", 3]), "step": st.integers(-1, 3) | scalars, "state": states,
        "steps_left": st.integers(-1, 5) | scalars, "time_left": st.floats(-1, 5) | scalars,
        "instance": st.sampled_from([h.mdp.name, "sysadmin_inst_mdp__77"]) | scalars,
        "agent": st.sampled_from(["random", "noop", "nobody"]) | scalars,
        "options": st.dictionaries(st.sampled_from(["seed", "lookahead", "x"]), scalars, max_size=2) | scalars,
        "seed": st.integers(-1, 5) | scalars,
    })

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(bodies)
    def check(body: dict) -> None:
        if body.get("session") == sid and body["type"] == "close":
            body["type"] = "status"                 # keep the session for the next examples
        reply = h.call(**body)
        if isinstance(reply, P.ErrorReply):
            assert not reply.message.startswith("internal error"), reply.message

    try:
        check()
        assert not h.events("internal_error")
    finally:
        h.close_all()


class RecordingCompiler(CompileService):
    """A compile service that records what ``instance`` receives and refuses it (no compiler process)."""

    def __init__(self, settings: DaemonSettings) -> None:
        super().__init__(settings, lambda *args, **kwargs: None)
        self.received: list[tuple[Any, ...]] = []

    def instance(self, *args: Any) -> Any:
        self.received.append(args)
        raise RequestError("recorded", "instance_text")


def test_rddl_reaches_the_compile_service_as_the_bytes_the_client_sent(pool: WorkerPool, mdp_file: Path) -> None:
    compiler = RecordingCompiler(DaemonSettings(planner_id="core"))
    h = Harness(pool, mdp_file, compiler)
    domain, instance = "domain d { // é\n}".encode(), b"instance i { \xff\xfe }"       # the daemon never decodes them
    reply = P.decode_reply(h.core.handle(P.encode(P.OpenRequest(domain_rddl=domain, instance_rddl=instance))))
    assert reply == P.ErrorReply("recorded", "instance_text", "request")
    assert [args[:2] for args in compiler.received] == [(domain, instance)]
    h.close_all()
