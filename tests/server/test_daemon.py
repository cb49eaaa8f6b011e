"""The daemon over real Zenoh sessions on loopback, as a subprocess on a free port."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from client.daemon.play import play
from client.daemon.session import PlannerError, PlannerSession, PlannerUnavailable
from planner.agents import build_agent
from planner.mdp import FactoredMDP
from planner.simulator import run_episode
from server import protocol as P
from tests.server.fake_agents import AGENTS, SleepyAgent
from tests.server.helpers import Proc, boolean_mdp, free_port, start_daemon, wait_for_planners, write_config


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Proc, str, FactoredMDP, Path]]:
    tmp = tmp_path_factory.mktemp("daemon")
    mdp = boolean_mdp(seed=2, n=8, n_actions=5, horizon=15)
    mdp.save(tmp / "mdp.npz")
    config = write_config(tmp / "daemon.json5", {"plugins": {"ippc": {"agents": AGENTS, "session_ttl": 600,
                                                                       "client_inflight": 32}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp, "--config", str(config), "--agent", "random", "--workers", "2", "--listen", endpoint,
                      "--planner-id", "main", "--mdp", str(tmp / "mdp.npz")) as daemon:
        yield daemon, endpoint, mdp, tmp


def test_discovery_and_status(served: tuple[Proc, str, FactoredMDP, Path]) -> None:
    daemon, endpoint, mdp, _ = served
    assert "main" in daemon.ready_line
    assert wait_for_planners(endpoint, ["main"], timeout=5.0) == ["main"]
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent=None, timeout=10) as s:
        assert s.planner_id == "main" and s.agent == "random" and s.horizon == mdp.horizon
        assert s.state_names == mdp.state_names and s.action_fluents == mdp.action_fluents
        status = s.status()
        assert status["planner"] == "main" and status["workers"] == 2 and status["sessions"] >= 1


def test_full_episodes_equal_the_in_process_agent(served: tuple[Proc, str, FactoredMDP, Path]) -> None:
    _, endpoint, mdp, _ = served
    report = play(mdp, episodes=3, seed=40, endpoint=endpoint, agent="random", options={"seed": 9}, timeout=10)
    for k, played in enumerate(report.episodes):
        reference = run_episode(mdp, build_agent("random", mdp, seed=9), 40 + k)
        assert played.episode.actions.tolist() == reference.actions.tolist()
        assert (played.episode.states == reference.states).all()
        assert played.episode.total == pytest.approx(reference.total)
        assert played.planners == ("main",) and played.reconnects == 0 and played.fallbacks == 0
    assert len({a for p in report.episodes for a in p.episode.actions.tolist()}) > 2


def test_thirty_concurrent_episodes_complete(served: tuple[Proc, str, FactoredMDP, Path]) -> None:
    _, endpoint, mdp, _ = served

    def one(seed: int) -> list[int]:
        report = play(mdp, episodes=1, seed=seed, endpoint=endpoint, agent="random", options={"seed": seed},
                      planner_id="main", timeout=30)
        return report.episodes[0].episode.actions.tolist()

    with ThreadPoolExecutor(30) as pool:
        results = list(pool.map(one, range(100, 130), timeout=120))
    for seed, actions in zip(range(100, 130), results, strict=True):
        assert actions == run_episode(mdp, build_agent("random", mdp, seed=seed), seed).actions.tolist()


def test_malformed_messages_get_errors_while_another_episode_goes_on(
        served: tuple[Proc, str, FactoredMDP, Path]) -> None:
    import zenoh

    from client.daemon.session import client_config

    _, endpoint, mdp, _ = served
    results: dict[str, object] = {}
    first_episode_done, errors_sent = threading.Event(), threading.Event()

    def pause_after_first(e: int, _played: object) -> None:
        if e == 0:
            first_episode_done.set()
            errors_sent.wait(30)

    def background() -> None:
        try:
            results["report"] = play(mdp, episodes=4, seed=7, endpoint=endpoint, agent="random",
                                     options={"seed": 1}, planner_id="main", timeout=20,
                                     on_episode=pause_after_first)
        except Exception as exc:  # noqa: BLE001 -- reported by the assertion below
            results["error"] = exc

    thread = threading.Thread(target=background)
    thread.start()
    assert first_episode_done.wait(30)     # the other client's session is open, mid-run
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="random", planner_id="main", timeout=10) as s:
        good_state = {name: False for name in mdp.state_names}
        cases = [
            (b"\x00\x01garbage", "not UTF-8|not valid JSON", None),
            (b"{", "not valid JSON", None),
            (json.dumps({"schema": 99, "type": "status"}).encode(), "unsupported schema version 99", "schema"),
            (json.dumps({"schema": P.SCHEMA, "type": "fly"}).encode(), "unknown message type 'fly'", "type"),
            (json.dumps({"schema": P.SCHEMA, "type": "act", "session": "zz", "token": "t", "step": 0,
                         "state": good_state, "steps_left": 1}).encode(), "unknown session 'zz'", "session"),
            (json.dumps({"schema": P.SCHEMA, "type": "act", "session": s.session_id, "token": s._token, "step": 0,
                         "state": {**good_state, "ghost(x9)": True}, "steps_left": 3}).encode(),
             r"unknown state fluent\(s\) 'ghost\(x9\)'", "state"),
            (json.dumps({"schema": P.SCHEMA, "type": "act", "session": s.session_id, "token": s._token, "step": 0,
                         "state": {k: v for k, v in list(good_state.items())[1:]}, "steps_left": 3}).encode(),
             "missing state fluent", "state"),
            (json.dumps({"schema": P.SCHEMA, "type": "act", "session": s.session_id, "token": s._token, "step": 0,
                         "state": {**good_state, "x3": 0.5}, "steps_left": 3}).encode(),
             "x3 must be a boolean, got 0.5", "state.x3"),
            (json.dumps({"schema": P.SCHEMA, "type": "act", "session": s.session_id, "token": s._token, "step": 5,
                         "state": good_state, "steps_left": 3}).encode(), "step 5 is out of order", "step"),
            (json.dumps({"schema": P.SCHEMA, "type": "open", "domain_text": "x" * (2 * 1024 * 1024),
                         "instance_text": "y"}).encode(), "exceeds the limit of 1048576 bytes", None),
        ]
        with zenoh.open(client_config(endpoint, 10.0)) as raw:
            for payload, match, field in cases:
                replies = list(raw.get("ippc/planner/main/rpc", payload=payload, timeout=10))
                assert len(replies) == 1 and replies[0].ok is not None, payload[:60]
                reply = P.decode_reply(replies[0].ok.payload.to_bytes())
                assert isinstance(reply, P.ErrorReply), payload[:60]
                assert __import__("re").search(match, reply.message), reply.message
                assert reply.field == field
        with pytest.raises(PlannerError, match="step 3 is out of order") as info:
            s.act(3, good_state, 3)
        assert info.value.field == "step"
        assert s.act(0, good_state, 3).action_index in range(mdp.n_actions)   # the session still works
    errors_sent.set()
    thread.join(60)
    assert "error" not in results, results.get("error")
    report = results["report"]
    for k, played in enumerate(report.episodes):  # type: ignore[attr-defined]
        assert played.episode.actions.tolist() == run_episode(mdp, build_agent("random", mdp, seed=1),
                                                              7 + k).actions.tolist()


def test_no_daemon_is_a_clear_error_within_the_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start = time.monotonic()
    with pytest.raises(PlannerUnavailable, match=f"cannot connect to a planner daemon or router at {endpoint}"):
        PlannerSession(endpoint=endpoint, instance="x", timeout=1.5)
    assert time.monotonic() - start < 1.5 + 5.0


def test_kill_gives_a_clear_error_and_a_restarted_daemon_continues(tmp_path: Path) -> None:
    mdp = boolean_mdp(seed=3, n=6, n_actions=4, horizon=12)
    mdp.save(tmp_path / "mdp.npz")
    config = write_config(tmp_path / "d.json5", {"plugins": {"ippc": {"agents": AGENTS}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ("--config", str(config), "--agent", "sleepy", "--option", "sleep=0.15", "--listen", endpoint,
            "--planner-id", "phoenix", "--mdp", str(tmp_path / "mdp.npz"))
    first = start_daemon(tmp_path, *args, name="first")
    second: Proc | None = None
    try:
        # 1. a session whose daemon is killed gets PlannerUnavailable, well within its timeout
        with PlannerSession(endpoint=endpoint, instance=mdp.name, agent=None, timeout=8) as s:
            s.start_episode(0)
            s.act(0, mdp.init_state, mdp.horizon)
            first.proc.kill()
            first.wait(10)
            start = time.monotonic()
            with pytest.raises(PlannerUnavailable, match="no answer from planner phoenix"):
                s.act(1, mdp.init_state, mdp.horizon - 1)
            assert time.monotonic() - start < 8
        # 2. an episode in progress survives a kill and restart: the client resumes from its current step
        first = start_daemon(tmp_path, *args, name="first-again")
        outcome: dict[str, object] = {}

        def run() -> None:
            try:
                outcome["report"] = play(mdp, episodes=1, seed=5, endpoint=endpoint, timeout=20,
                                         reconnect_seconds=60)
            except Exception as exc:  # noqa: BLE001 -- checked below
                outcome["error"] = exc

        thread = threading.Thread(target=run)
        thread.start()
        deadline = time.monotonic() + 30
        while not any(e.get("event") == "decision" and e.get("step", 0) >= 3 for e in first.log_events()):
            assert time.monotonic() < deadline, "the episode did not start"
            time.sleep(0.05)
        first.proc.kill()
        first.wait(10)
        second = start_daemon(tmp_path, *args, name="second")
        thread.join(90)
        assert not thread.is_alive()
        assert "error" not in outcome, outcome.get("error")
        played = outcome["report"].episodes[0]  # type: ignore[attr-defined]
        assert played.reconnects == 1 and played.planners == ("phoenix", "phoenix")
        reference = run_episode(mdp, SleepyAgent(mdp, sleep=0.0), 5)
        assert played.episode.actions.tolist() == reference.actions.tolist()
        assert played.episode.total == pytest.approx(reference.total)
        resumed = [e for e in second.log_events() if e.get("event") == "decision"]
        assert resumed and resumed[0]["step"] >= 3 and resumed[-1]["step"] == mdp.horizon - 1
    finally:
        first.stop()
        if second is not None:
            second.stop()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_finishes_in_flight_steps_and_exits_zero(tmp_path: Path, sig: signal.Signals) -> None:
    mdp = boolean_mdp(seed=4, n=4, n_actions=3, horizon=5)
    mdp.save(tmp_path / "mdp.npz")
    config = write_config(tmp_path / "d.json5", {"plugins": {"ippc": {"agents": AGENTS, "shutdown_grace": 5}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log_file = tmp_path / "decisions.jsonl"
    daemon = start_daemon(tmp_path, "--config", str(config), "--agent", "sleepy", "--option", "sleep=1.0",
                          "--listen", endpoint, "--planner-id", "term", "--mdp", str(tmp_path / "mdp.npz"),
                          "--log-file", str(log_file))
    try:
        with PlannerSession(endpoint=endpoint, instance=mdp.name, agent=None, timeout=10) as s:
            answer: dict[str, object] = {}
            thread = threading.Thread(target=lambda: answer.setdefault("reply", s.act(0, mdp.init_state, 5)))
            thread.start()
            time.sleep(0.3)
            daemon.signal(sig)
            thread.join(15)
            reply = answer["reply"]
            assert reply.action_index == 1 and "fallback" not in reply.diagnostics   # finished, not abandoned
            assert daemon.wait(15) == 0
        logged = [json.loads(line) for line in log_file.read_text().splitlines()]
        events = [e["event"] for e in logged]
        assert events.index("shutdown") < events.index("stopped")
        decision = next(e for e in logged if e["event"] == "decision")
        assert decision["action"] == 1 and decision["value"] == 1.5 and decision["iterations"] == 7
        assert next(e for e in logged if e["event"] == "stopped")["in_flight_finished"] is True
        assert not daemon.log_events()          # with --log-file, nothing JSON on stderr
    finally:
        daemon.stop()


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["vbp", "vilp", "arollout", "sogbofa"])
def test_planner_episode_on_a_shipped_instance_equals_in_process(tmp_path: Path, agent: str) -> None:
    """The real thing: a planner on sysadmin_inst_mdp__1, compiled by the daemon from its name."""
    from planner.rddl import catalog

    mdp = catalog.load("sysadmin_inst_mdp__1")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path, "--agent", agent, "--lookahead", "4", "--listen", endpoint):
        report = play(mdp, episodes=2, seed=11, endpoint=endpoint, agent=None, timeout=120)
    for k, played in enumerate(report.episodes):
        reference = run_episode(mdp, build_agent(agent, mdp, lookahead=4), 11 + k)
        assert played.episode.actions.tolist() == reference.actions.tolist()
        assert played.episode.total == pytest.approx(reference.total)
        assert played.fallbacks == 0
