"""The daemon's request threads (server.daemon) with stand-ins for zenoh's queries: opens have threads of their own,
so that an open session's acts never queue behind opens that wait (for a compilation, here one that never ends
until the test lets it)."""

from __future__ import annotations

import functools
import io
import threading
from pathlib import Path
from typing import Any

from server import daemon
from server import protocol as P
from server.compiler import CompileService
from server.config import DaemonSettings
from server.core import JsonLog, PlannerCore
from server.errors import RequestError
from server.pool import WorkerPool
from tests.server.fake_agents import AGENTS

WAIT = 60.0          # a bound on every wait: reached only when the behaviour under test is broken


class Payload:
    """What the daemon reads of a zenoh ``ZBytes``."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def __len__(self) -> int:
        return len(self._data)

    def to_bytes(self) -> bytes:
        return self._data


class Query:
    """What the daemon uses of a zenoh ``Query``; ``answered`` is set by its reply."""

    def __init__(self, message: P.Request, key_expr: str = "ippc/planner/routing/rpc") -> None:
        self.payload = Payload(P.encode(message))
        self.key_expr = key_expr
        self.answered = threading.Event()
        self.reply_bytes = b""

    def reply(self, key_expr: str, payload: bytes) -> None:
        self.reply_bytes = payload
        self.answered.set()

    def __enter__(self) -> Query:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def decoded(self) -> P.Reply:
        assert self.answered.wait(WAIT), "no reply"
        return P.decode_reply(self.reply_bytes)


class StuckCompiler(CompileService):
    """A compile service whose compilations wait until ``release`` is set (no compiler process)."""

    def __init__(self, settings: DaemonSettings) -> None:
        super().__init__(settings, lambda *args, **kwargs: None)
        self.release = threading.Event()
        self.waiting = threading.Semaphore(0)

    def instance(self, *args: Any) -> Any:
        self.waiting.release()
        self.release.wait(WAIT)
        raise RequestError("released", "instance_text")


def test_acts_do_not_queue_behind_opens_that_wait(pool: WorkerPool, mdp_file: Path) -> None:
    settings = DaemonSettings(planner_id="routing", agent="random", mdp_files=(str(mdp_file),), agents=AGENTS,
                              workers=len(pool.workers))
    compiler = StuckCompiler(settings)
    core = PlannerCore(settings, pool, JsonLog(io.StringIO()), compiler)
    requests, opens = daemon.RequestThreads(4), daemon.RequestThreads(2, "ippc-open")
    try:
        name = next(iter(core._named))
        opened = P.decode_reply(core.handle(P.encode(P.OpenRequest(instance=name, client="honest"))))
        assert isinstance(opened, P.OpenedReply)
        reset = Query(P.ResetRequest(opened.session, opened.token, 0))
        requests.put(functools.partial(daemon._answer, reset, core, opens))
        assert isinstance(reset.decoded(), P.OkReply)
        stuck = [Query(P.OpenRequest(domain_rddl=b"domain", instance_rddl=b"instance %d" % i, client=f"greedy{i}"))
                 for i in range(10)]                  # more opens than there are request threads of either kind
        for query in stuck:
            requests.put(functools.partial(daemon._answer, query, core, opens))
        for _ in range(2):                            # both open threads are in a compilation
            assert compiler.waiting.acquire(timeout=WAIT)
        act = Query(P.ActRequest(opened.session, opened.token, 0, [0] * len(opened.state_names), 10))
        requests.put(functools.partial(daemon._answer, act, core, opens))
        reply = act.decoded()
        assert isinstance(reply, P.ActionReply) and not compiler.release.is_set()
        assert not any(query.answered.is_set() for query in stuck)
        compiler.release.set()
        assert all(isinstance(query.decoded(), P.ErrorReply) for query in stuck)
    finally:
        compiler.release.set()
        requests.stop()
        opens.stop()
        for sid in list(core._sessions):
            core._drop(core._sessions[sid], "close")


def test_with_identity_from_key_the_client_is_the_key_not_the_claimed_name(pool: WorkerPool, mdp_file: Path) -> None:
    settings = DaemonSettings(planner_id="routing", agent="random", mdp_files=(str(mdp_file),), agents=AGENTS,
                              workers=len(pool.workers), identity_from_key=True, client_sessions=1)
    log = io.StringIO()
    core = PlannerCore(settings, pool, JsonLog(log))
    requests, opens = daemon.RequestThreads(2), daemon.RequestThreads(2, "ippc-open")
    name = next(iter(core._named))

    def answer(key: str, message: P.Request) -> P.Reply:
        query = Query(message, key)
        requests.put(functools.partial(daemon._answer, query, core, opens))
        return query.decoded()

    try:
        for key in ("ippc/planner/routing/rpc", "ippc/planner/routing/rpc/*", "ippc/planner/routing/rpc/a/b"):
            refused = answer(key, P.OpenRequest(instance=name, client="bob"))
            assert isinstance(refused, P.ErrorReply) and refused.field == "key" and refused.reason == "request"
        opened = answer("ippc/planner/routing/rpc/bob", P.OpenRequest(instance=name, client="first-name"))
        assert isinstance(opened, P.OpenedReply)
        assert [s.client for s in core._sessions.values()] == ["bob"]
        again = answer("ippc/planner/*/rpc/bob", P.OpenRequest(instance=name, client="second-name"))
        assert isinstance(again, P.ErrorReply) and again.reason == "busy" and "client 'bob'" in again.message
        other = answer("ippc/planner/routing/rpc/carol", P.OpenRequest(instance=name, client="first-name"))
        assert isinstance(other, P.OpenedReply)
    finally:
        requests.stop()
        opens.stop()
        for sid in list(core._sessions):
            core._drop(core._sessions[sid], "close")
        core.close()
