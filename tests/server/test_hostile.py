"""Hostile clients against a real daemon on loopback (issue 14): a 400-object compile, a client that gives up on a
slow compile, a session flood, greedy options, a foreign client acting on a session, SIGTERM and SIGKILL during a
compile. Every wait is bounded and waits on an event (a logged line, a socket, a pidfd), never on a sleep."""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from client.daemon.session import PlannerError, PlannerSession, PlannerUnavailable, client_config
from planner.mdp import FactoredMDP
from server import protocol as P
from server.compiler import text_key
from tests.server.fake_agents import AGENTS, Gate
from tests.server.helpers import Proc, boolean_mdp, descendants, free_port, start_daemon, wait_all_gone, write_config
from tests.server.rddl_texts import SYSADMIN_DOMAIN, sysadmin_instance

SLOW_RDDL = sysadmin_instance(50, 45_000)      # 0.9 MB of valid RDDL (below max_payload_bytes): seconds to parse


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Proc, str, FactoredMDP]]:
    """A daemon with two workers and the default limits and quotas."""
    tmp = tmp_path_factory.mktemp("hostile")
    mdp = boolean_mdp(seed=9, n=6, n_actions=4, horizon=20)
    mdp.save(tmp / "mdp.npz")
    config = write_config(tmp / "daemon.json5", {"plugins": {"ippc": {"agents": AGENTS}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp, "--config", str(config), "--agent", "random", "--workers", "2", "--listen", endpoint,
                      "--planner-id", "shared", "--mdp", str(tmp / "mdp.npz")) as daemon:
        yield daemon, endpoint, mdp


def session(endpoint: str, mdp: FactoredMDP, name: str, **kwargs: Any) -> PlannerSession:
    kwargs.setdefault("instance", mdp.name)
    return PlannerSession(endpoint=endpoint, agent=kwargs.pop("agent", None), timeout=kwargs.pop("timeout", 30),
                          client_name=name, **kwargs)


def plays(s: PlannerSession, steps: int, mdp: FactoredMDP, time_left: float | None = None) -> bool:
    """``steps`` decisions, all the planner's own (no error, no noop fallback)."""
    s.start_episode(0)
    return all("fallback" not in s.act(t, mdp.init_state, mdp.horizon - t, time_left).diagnostics
               for t in range(steps))


class RawClient:
    """A zenoh client sending hand-made requests (what any peer on the network can do)."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        self.zs = zenoh.open(client_config(endpoint, 10.0))

    def send(self, planner: str, **body: Any) -> P.Reply:
        replies = list(self.zs.get(f"ippc/planner/{planner}/rpc", payload=json.dumps({"schema": P.SCHEMA, **body}),
                                   timeout=30))
        assert len(replies) == 1 and replies[0].ok is not None
        return P.decode_reply(replies[0].ok.payload.to_bytes())

    def close(self) -> None:
        self.zs.close()


def test_a_400_object_compile_is_refused_at_once_and_the_others_play_on(
        served: tuple[Proc, str, FactoredMDP]) -> None:
    daemon, endpoint, mdp = served
    with session(endpoint, mdp, "bystander") as bystander:
        assert plays(bystander, 3, mdp)
        with pytest.raises(PlannerError, match=r"lists 400 objects; the limit is 300 \(compile_max_objects\)") as info:
            session(endpoint, mdp, "big", instance=None, domain_text=SYSADMIN_DOMAIN,
                    instance_text=sysadmin_instance(400))
        assert info.value.reason == "limit" and info.value.field == "instance_text"
        assert plays(bystander, 3, mdp)
        assert bystander.status()["compiles"] == 0            # nothing was compiled, let alone cached
    assert daemon.wait_for_event("compile_refused", 10, lambda e: e["kind"] == "limit")


def test_a_client_that_gives_up_cancels_its_compile(served: tuple[Proc, str, FactoredMDP]) -> None:
    daemon, endpoint, mdp = served
    with session(endpoint, mdp, "warm-up", instance=None, domain_text=SYSADMIN_DOMAIN,
                 instance_text=sysadmin_instance(3)):
        pass                                                   # the compiler process is up
    # SLOW_RDDL takes about 3 CPU seconds to compile on a 2-core machine of ours: the client gives up well before
    with pytest.raises(PlannerUnavailable, match="did not answer open within 0.5 s"):
        session(endpoint, mdp, "impatient", instance=None, domain_text=SYSADMIN_DOMAIN, instance_text=SLOW_RDDL,
                timeout=0.5)
    slow_key = text_key(SYSADMIN_DOMAIN.encode(), SLOW_RDDL.encode())[:16]
    started = daemon.wait_for_event("compile_started", 10, lambda e: e["key"] == slow_key)
    cancelled = daemon.wait_for_event("compile_cancelled", 30, lambda e: e["key"] == slow_key)
    assert cancelled["why"] == "every request waiting for it gave up"
    # the compilation was interrupted, not its process: the same process compiles the next text
    with session(endpoint, mdp, "next", instance=None, domain_text=SYSADMIN_DOMAIN, instance_text=sysadmin_instance(4)):
        pass
    next_key = text_key(SYSADMIN_DOMAIN.encode(), sysadmin_instance(4).encode())[:16]
    assert daemon.wait_for_event("compile_started", 10, lambda e: e["key"] == next_key)["pid"] == started["pid"]
    assert not [e for e in daemon.events("compile_killed") if e["key"] == slow_key]


def test_a_session_flood_locks_out_only_the_flooder(served: tuple[Proc, str, FactoredMDP]) -> None:
    _, endpoint, mdp = served
    flooder = RawClient(endpoint)
    opened: list[P.OpenedReply] = []
    try:
        while len(opened) < 300:
            reply = flooder.send("shared", type="open", instance=mdp.name, client="flooder")
            if isinstance(reply, P.ErrorReply):
                break
            assert isinstance(reply, P.OpenedReply)
            opened.append(reply)
        assert isinstance(reply, P.ErrorReply) and reply.reason == "busy"
        assert f"client 'flooder' already has {len(opened)} sessions" in reply.message and len(opened) == 64
        with session(endpoint, mdp, "latecomer") as latecomer:          # everyone else still gets in
            assert plays(latecomer, 2, mdp)
    finally:
        for o in opened:
            flooder.send("shared", type="close", session=o.session, token=o.token)
        flooder.close()


def test_greedy_options_are_refused_and_a_long_decision_delays_only_its_client(
        served: tuple[Proc, str, FactoredMDP]) -> None:
    _, endpoint, mdp = served
    for options, field in (({"lookahead": 10_000}, "options.lookahead"), ({"iterations": 10**9}, "options.iterations")):
        with pytest.raises(PlannerError, match="above") as info:
            session(endpoint, mdp, "greedy", agent="vbp", options=options)
        assert info.value.reason == "limit" and info.value.field == field
    gate = Gate()
    greedy = [session(endpoint, mdp, "greedy", agent="blocking", options={"port": gate.port}) for _ in range(2)]
    try:
        with session(endpoint, mdp, "victim") as victim:
            greedy[0].start_episode(0)
            thread = threading.Thread(target=greedy[0].act, args=(0, mdp.init_state, mdp.horizon))
            thread.start()
            gate.wait_started()                    # a greedy decision holds its worker ...
            assert plays(victim, 5, mdp, time_left=20.0)            # ... and the victim plays on, on the other
            gate.release()
            thread.join(60)
    finally:
        gate.close()
        for s in greedy:
            s.close()


def test_a_foreign_client_cannot_act_on_or_close_a_session(served: tuple[Proc, str, FactoredMDP]) -> None:
    _, endpoint, mdp = served
    mallory = RawClient(endpoint)
    try:
        with session(endpoint, mdp, "alice") as alice:
            alice.start_episode(0)
            state = [int(v) for v in mdp.init_state]
            for body in ({"type": "act", "step": 0, "state": state, "steps_left": 3},
                         {"type": "reset", "seed": 5}, {"type": "close"}):
                for token in ({"token": "f" * 32}, {}):
                    reply = mallory.send("shared", session=alice.session_id, **token, **body)
                    assert isinstance(reply, P.ErrorReply) and reply.field == "token", reply
            assert plays(alice, 3, mdp)            # alice's episode was neither advanced, reset nor closed
    finally:
        mallory.close()


def test_oversized_requests_never_reach_the_daemon_and_the_others_play_on(
        served: tuple[Proc, str, FactoredMDP]) -> None:
    """Requests over 4x max_payload_bytes (1 MiB by default) are dropped by zenoh (the daemon's low_pass_filter):
    the client gets no reply, which the daemon would have sent for any request it was handed. The same
    link carries three of them (zenoh's receive limit alone drops the first 8 MiB one of a link, not the next ones).
    A request between 1x and 4x reaches the daemon, which refuses it before decoding."""
    daemon, endpoint, mdp = served
    raw = RawClient(endpoint)
    try:
        huge = b"{" + b" " * (8 * 2**20) + b"}"
        for _ in range(3):       # the first of a link times out (dropped by the receive limit), the others end at once
            assert all(r.ok is None for r in raw.zs.get("ippc/planner/shared/rpc", payload=huge, timeout=5))
        middle = b"{" + b" " * (2 * 2**20) + b"}"
        replies = list(raw.zs.get("ippc/planner/shared/rpc", payload=middle, timeout=30))
        assert len(replies) == 1 and replies[0].ok is not None
        reply = P.decode_reply(replies[0].ok.payload.to_bytes())
        assert isinstance(reply, P.ErrorReply) and f"payload of {len(middle)} bytes exceeds" in reply.message
        refused = [e["message"] for e in daemon.log_events() if "bytes exceeds the limit" in e.get("message", "")]
        assert not any(str(len(huge)) in message for message in refused)
    finally:
        raw.close()
    with pytest.raises(PlannerUnavailable, match=r"dropped this request of \d+ bytes"):
        session(endpoint, mdp, "hoarder", instance=None, domain_text=SYSADMIN_DOMAIN, instance_text=" " * 2**23,
                timeout=5)
    with session(endpoint, mdp, "bystander") as s:
        assert plays(s, 3, mdp)


def slow_compile_in_flight(tmp_path: Path, grace: float) -> tuple[Proc, threading.Thread, dict[str, Any],
                                                                   list[int]]:
    """A daemon of its own, in the middle of compiling ``SLOW_RDDL`` for a client; returns it, the client's thread,
    its outcome and the daemon's descendant processes (workers, compiler, multiprocessing's resource tracker)."""
    mdp = boolean_mdp(seed=1, n=3, n_actions=2, horizon=4)
    mdp.save(tmp_path / "mdp.npz")
    config = write_config(tmp_path / "d.json5", {"plugins": {"ippc": {"shutdown_grace": grace}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = start_daemon(tmp_path, "--config", str(config), "--agent", "noop", "--listen", endpoint,
                          "--planner-id", "victim", "--mdp", str(tmp_path / "mdp.npz"))
    outcome: dict[str, Any] = {}

    def client() -> None:
        try:
            session(endpoint, mdp, "compiling", instance=None, domain_text=SYSADMIN_DOMAIN, instance_text=SLOW_RDDL,
                    timeout=120)
            outcome["opened"] = True  # the compile finished within the shutdown's grace period
        except (PlannerError, PlannerUnavailable) as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=client)
    thread.start()
    started = daemon.wait_for_event("compile_started", 120)
    family = descendants(daemon.proc.pid)
    assert started["pid"] in family and len(family) >= 3       # a worker, the compiler, the resource tracker
    return daemon, thread, outcome, family


def test_sigterm_during_a_compile_exits_within_the_grace_period(tmp_path: Path) -> None:
    daemon, thread, outcome, family = slow_compile_in_flight(tmp_path, grace=2.0)
    try:
        daemon.signal(signal.SIGTERM)
        assert daemon.wait(2.0 + 8.0) == 0                     # the grace period, then a few seconds of cleanup
        assert wait_all_gone(family, 10) == []                 # no child outlives it, not even the resource tracker
        thread.join(30)
        # the client was told (an error, or its session if the warm compiler finished within the grace period),
        # not left hanging
        assert not thread.is_alive() and ("error" in outcome or "opened" in outcome)
    finally:
        daemon.stop()


def test_sigkill_during_a_compile_leaves_no_process_behind(tmp_path: Path) -> None:
    daemon, thread, _, family = slow_compile_in_flight(tmp_path, grace=2.0)
    try:
        daemon.signal(signal.SIGKILL)
        daemon.wait(10)
        assert wait_all_gone(family, 10) == []
        thread.join(150)
    finally:
        daemon.stop()
