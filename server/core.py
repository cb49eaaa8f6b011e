"""The daemon's request handling, independent of Zenoh: sessions, their owners and quotas, deadlines and failures.

``PlannerCore.handle(payload) -> bytes`` turns one request into one reply and never raises (``decode`` then
``serve``, which the daemon runs on different threads for opens). Malformed input, unknown
sessions, refused work and failing planners become ``error`` replies whose ``reason`` says which (``request``,
``limit``, ``planner``, ``internal``); a planner failure is logged with the worker's traceback. The one decision that
is not the planner's own is a deadline overrun: noop is played (a late decision is useless to the simulator) and
``diagnostics["fallback"]`` says so. Planning runs in the worker pool, compilation in ``server.compiler``.

Sessions: a session is usable only with the secret ``token`` of its ``opened`` reply. It counts against its client's
quotas (``DaemonSettings``: ``client_sessions``, ``client_inflight``), is placed by ``server.quotas.place``, and its
idle time (``session_ttl``) runs from the moment it became usable. A worker holds an MDP as long as one of its sessions
uses it. The CPU seconds of each decision, agent build and compilation are charged to its client
(``server.fairshare``), whose decisions and builds run at the priority of its decayed usage
(``DaemonSettings.share_policy``) while several clients are active (``WorkerPool.contended``).
"""

from __future__ import annotations

import hmac
import json
import secrets
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import TimeoutError as FutureTimeout
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import IO, Any

from planner.agents.schedule import decision_fraction
from server import protocol as P
from server.compiler import CompiledInstance, CompileService
from server.config import DaemonSettings
from server.errors import RequestError
from server.fairshare import Usage, group_niceness
from server.pool import CommandFailed, Worker, WorkerDied, WorkerPool
from server.quotas import place, resolved_options

ANONYMOUS = "anonymous"      # the client of open requests that name none


@dataclass
class PlanningSession:
    """A client's session: its agent lives in ``worker`` (opened at ``worker_generation``); ``ready`` once usable."""

    sid: str
    token: str
    client: str
    instance: CompiledInstance
    agent: str
    options: dict[str, Any]
    step_seconds: float | None
    worker: Worker
    worker_generation: int
    seed: int | None = None
    schedule: list[float] | None = None          # the agent's schedule_weights (None: even), from its worker
    next_step: int = 0
    ready: bool = False
    last_used: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def worker_index(self) -> int:
        return self.worker.index


class JsonLog:
    """One JSON object per line, to ``stream`` (thread-safe)."""

    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream
        self._lock = threading.Lock()

    def __call__(self, event: str, **fields: Any) -> None:
        line = json.dumps({"time": round(time.time(), 6), "event": event, **P.json_safe(fields)}, sort_keys=False)
        with self._lock:
            self._stream.write(line + "\n")
            self._stream.flush()


class PlannerCore:
    """Sessions and request dispatch for one daemon (``planner_id``), on top of a ``WorkerPool`` and a
    ``CompileService`` (made here unless given; ``close`` stops the one made here)."""

    def __init__(self, settings: DaemonSettings, pool: WorkerPool, log: JsonLog | None = None,
                 compiler: CompileService | None = None) -> None:
        from planner.agents import REGISTRY

        REGISTRY.update(settings.agents)          # option checks resolve the extra agents here too
        self.settings = settings
        self.pool = pool
        self.log = log or JsonLog(sys.stderr)
        policy = settings.share_policy
        self._fair = None if policy is None else policy.wire         # sent with each decision and agent build
        self.usage = Usage(settings.fair_half_life)   # decayed CPU seconds of decisions and compilations, by client
        self._own_compiler = compiler is None
        self.compiler = compiler or CompileService(settings, self.log, charge=self.usage.charge)
        self.accepting = True
        self._sessions: dict[str, PlanningSession] = {}
        self._opening: Counter[str] = Counter()      # opens in progress, by client
        self._busy: Counter[str] = Counter()         # requests in progress, by client
        self._lock = threading.Lock()
        self._inflight = 0
        self._idle = threading.Condition(self._lock)
        self._named: dict[str, CompiledInstance] = {}
        self._seen: dict[str, float] = {}                  # when each recently active client was last seen
        for path in settings.mdp_files:
            instance = CompiledInstance.of_file(path)
            self._named[instance.info.name] = instance

    # ------------------------------------------------------------------------------------------ entry point
    def handle(self, payload: bytes) -> bytes:
        """Serve one request; always returns an encoded reply."""
        request = self.decode(payload)
        return request if isinstance(request, bytes) else self.serve(request)

    def decode(self, payload: bytes) -> P.Request | bytes:
        """The request of ``payload``, or the encoded error reply if it is malformed (logged)."""
        try:
            return P.decode_request(payload, self.settings.max_payload_bytes, self.settings.max_json_bytes)
        except P.ProtocolError as exc:
            self.log("error", message=str(exc), field=exc.field, reason="request")
            return P.encode(P.ErrorReply(str(exc), exc.field))
        except Exception as exc:  # noqa: BLE001 -- the daemon keeps serving whatever happens
            self.log("internal_error", message=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            return P.encode(P.ErrorReply(f"internal error in planner {self.settings.planner_id}: "
                                         f"{type(exc).__name__}: {exc}", reason="internal"))

    def serve(self, request: P.Request) -> bytes:
        """Serve one decoded request; always returns an encoded reply."""
        with self._lock:
            self._inflight += 1
        try:
            if not self.accepting:
                raise RequestError(f"planner {self.settings.planner_id} is shutting down", reason="busy")
            reply = self._dispatch(request, time.monotonic())
        except P.ProtocolError as exc:
            reply = P.ErrorReply(str(exc), exc.field)
            self.log("error", message=str(exc), field=exc.field, reason="request")
        except RequestError as exc:
            reply = P.ErrorReply(str(exc), exc.field, exc.reason)
            self.log("error", message=str(exc), field=exc.field, reason=exc.reason)
        except Exception as exc:  # noqa: BLE001 -- the daemon keeps serving whatever happens
            self.log("internal_error", message=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            reply = P.ErrorReply(f"internal error in planner {self.settings.planner_id}: {type(exc).__name__}: {exc}",
                                 reason="internal")
        finally:
            with self._lock:
                self._inflight -= 1
                self._idle.notify_all()
        return P.encode(reply)

    def refuse(self, message: str, field: str | None = None, reason: str = "limit") -> bytes:
        """The encoded error reply of a request refused before ``handle`` (logged like the others)."""
        self.log("error", message=message, field=field, reason=reason)
        return P.encode(P.ErrorReply(message, field, reason))

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no request is in flight (at most ``timeout`` s); True if idle."""
        end = time.monotonic() + timeout
        with self._lock:
            while self._inflight > 0:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
        return True

    def close(self) -> None:
        """Stop the compilations (their requests fail at once); the daemon calls this on shutdown."""
        if self._own_compiler:
            self.compiler.close()

    def _dispatch(self, request: P.Request, received: float) -> P.Reply:
        if isinstance(request, P.StatusRequest):
            return P.StatusReply(self.settings.planner_id, self.settings.agent, len(self.pool.workers),
                                 self.n_sessions, self.compiler.compiles)
        if isinstance(request, P.OpenRequest):
            client = request.client or ANONYMOUS
            with self._work(client):
                return self._open(request, client, received)
        session = self._session(request.session, request.token)
        with self._work(session.client), session.lock:
            if session.sid not in self._sessions:
                raise RequestError(f"session {session.sid!r} was closed or expired meanwhile", "session")
            session.last_used = time.monotonic()
            if isinstance(request, P.ActRequest):
                return self._act(session, request)
            if isinstance(request, P.ResetRequest):
                self._ensure_agent(session)
                self._call(session.worker, "reset", session.sid, request.seed)
                session.seed, session.next_step = request.seed, request.step
                return P.OkReply(session.sid)
            self._drop(session, "close")
            return P.OkReply(session.sid)

    @contextmanager
    def _work(self, client: str) -> Iterator[None]:
        """Count one request of ``client`` in progress; refuse it beyond ``client_inflight``."""
        limit = self.settings.client_inflight
        with self._lock:
            if self._busy[client] >= limit:
                raise RequestError(f"client {client!r} already has {self._busy[client]} requests in progress on "
                                   f"planner {self.settings.planner_id} (client_inflight {limit})", reason="busy")
            self._busy[client] += 1
            self._note_activity(client)
        try:
            yield
        finally:
            with self._lock:
                self._busy[client] -= 1
                if not self._busy[client]:
                    del self._busy[client]
                self._note_activity(client)

    def _note_activity(self, client: str) -> None:
        """Record a request of ``client`` (caller holds the lock) and set the pool's ``contended`` flag: whether
        several clients are active (a request in progress or made within ``fair_half_life`` seconds)."""
        now = time.monotonic()
        self._seen[client] = now
        window = self.settings.fair_half_life
        self._seen = {c: t for c, t in self._seen.items() if now - t <= window or c in self._busy}
        self.pool.contended.value = int(len(self._seen) >= 2)

    def _session(self, sid: str, token: str) -> PlanningSession:
        with self._lock:
            session = self._sessions.get(sid)
        if session is None or not session.ready:
            raise RequestError(f"unknown session {sid!r} on planner {self.settings.planner_id} "
                               "(closed, expired, or opened on another daemon)", "session")
        if not hmac.compare_digest(session.token, token):
            self.log("wrong_token", session=sid)
            raise RequestError(f"session {sid!r} belongs to another client: wrong token", "token")
        return session

    # ----------------------------------------------------------------------------------------------- open
    def _instance(self, request: P.OpenRequest, client: str, until: float | None) -> CompiledInstance:
        if request.instance is not None:
            if request.instance in self._named:
                return self._named[request.instance]
            from planner.rddl import catalog

            try:
                files = catalog.find(request.instance)
            except catalog.UnknownInstanceError as exc:
                raise RequestError(str(exc), "instance") from None
            return self.compiler.instance(files.domain_path.read_bytes(), files.instance_path.read_bytes(),
                                          request.instance, "instance", until, client, self._niceness(client))
        return self.compiler.instance(request.domain_rddl or b"", request.instance_rddl or b"", "<open request>",
                                      "instance_text", until, client, self._niceness(client))

    def _niceness(self, client: str) -> int:
        """The scheduling-group niceness of a compilation for ``client``: its fair-share priority's
        (``server.fairshare.group_niceness``) while several clients are active, else 0."""
        policy = self.settings.share_policy
        if policy is None or not self.pool.contended.value:
            return 0
        return group_niceness(policy.priority(self.usage.of(client)))

    def _reserve(self, client: str) -> None:
        """Count an open of ``client`` against ``max_sessions`` and ``client_sessions``, or refuse it."""
        settings = self.settings
        with self._lock:
            total = len(self._sessions) + sum(self._opening.values())
            if total >= settings.max_sessions:
                raise RequestError(f"planner {settings.planner_id} already has {total} sessions "
                                   f"(max_sessions {settings.max_sessions})", reason="busy")
            mine = sum(1 for s in self._sessions.values() if s.client == client) + self._opening[client]
            if mine >= settings.client_sessions:
                raise RequestError(f"client {client!r} already has {mine} sessions on planner {settings.planner_id} "
                                   f"(client_sessions {settings.client_sessions})", reason="busy")
            self._opening[client] += 1

    def _open(self, request: P.OpenRequest, client: str, received: float) -> P.OpenedReply:
        settings = self.settings
        agent = request.agent or settings.agent
        options = {**(settings.options if agent == settings.agent else {}), **request.options}
        resolved_options(agent, options, settings)                  # refuse bad or greedy options before any work
        until = None if request.timeout is None else received + request.timeout
        self._reserve(client)
        session: PlanningSession | None = None
        try:
            instance = self._instance(request, client, until)
            info = instance.info
            resolved_options(agent, options, settings, info.horizon)
            with self._lock:
                worker = self.pool.workers[place(len(self.pool.workers), self._sessions.values(), client,
                                                 settings.workers_per_client)]
                session = PlanningSession(secrets.token_hex(8), secrets.token_hex(16), client, instance, agent,
                                          options, request.step_seconds or settings.step_seconds, worker,
                                          worker.generation, request.seed)
                self._sessions[session.sid] = session
                self._opening[client] -= 1
            resolved = self._open_agent(session)
            self._call(worker, "reset", session.sid, request.seed)
        except BaseException:
            with self._lock:
                if session is None:
                    self._opening[client] -= 1
                else:
                    self._sessions.pop(session.sid, None)
            if session is not None and session.worker.generation == session.worker_generation:
                session.worker.submit("drop", session.sid)
            raise
        finally:
            with self._lock:
                if not self._opening[client]:
                    del self._opening[client]
        session.last_used = time.monotonic()            # the idle time starts now, with a usable session
        session.ready = True
        self.log("open", session=session.sid, instance=info.name, agent=agent, options=resolved,
                 worker=worker.index, client=client)
        value_names = [list(names) for names in info.value_names] or [[] for _ in info.state_names]
        return P.OpenedReply(session.sid, session.token, settings.planner_id, info.name, list(info.state_names),
                             list(info.cardinality), list(info.action_fluents), info.horizon, agent, resolved,
                             value_names, session.schedule)

    def _open_agent(self, session: PlanningSession) -> dict[str, Any]:
        worker, instance = session.worker, session.instance
        worker.ensure_alive()
        session.worker_generation = worker.generation
        fair = (self._fair, self.usage.of(session.client))
        try:
            try:
                npz = None if instance.key in worker.loaded else instance.npz
                resolved, cpu, session.schedule = self._call(worker, "open", session.sid, instance.key, npz,
                                                             session.agent, session.options, *fair)
            except RequestError as exc:
                if not str(exc).startswith("_MissingMDP"):
                    raise
                resolved, cpu, session.schedule = self._call(worker, "open", session.sid, instance.key,
                                                             instance.npz, session.agent, session.options, *fair)
        except RequestError as exc:
            unknown_agent = str(exc).startswith("AgentError: unknown agent")
            raise RequestError(str(exc), "agent" if unknown_agent else "options", exc.reason) from None
        worker.loaded.add(instance.key)
        self.usage.charge(session.client, cpu)
        return resolved

    def _ensure_agent(self, session: PlanningSession) -> None:
        """Re-create the session's agent if its worker died and was restarted since it was opened."""
        if session.worker.alive and session.worker.generation == session.worker_generation:
            return
        self._open_agent(session)
        self._call(session.worker, "reset", session.sid, session.seed)
        self.log("reopen", session=session.sid, worker=session.worker.index)

    def _call(self, worker: Worker, command: str, *args: Any) -> Any:
        try:
            return worker.submit(command, *args).result(timeout=self.settings.max_step_seconds)
        except FutureTimeout:
            raise RequestError(f"worker {worker.index} did not answer {command} within "
                               f"{self.settings.max_step_seconds} s{self._kill_if_stuck(worker)}",
                               reason="planner") from None
        except CommandFailed as exc:
            raise RequestError(str(exc), reason="planner") from None
        except WorkerDied as exc:
            raise RequestError(str(exc), reason="planner") from None

    def _kill_if_stuck(self, worker: Worker) -> str:
        """Kill ``worker`` if one command has kept it busy for over ``max_step_seconds``; returns a remark."""
        busy = worker.busy_seconds()
        if busy < self.settings.max_step_seconds:
            return ""
        worker.kill()
        self.log("worker_killed", worker=worker.index, busy_seconds=round(busy, 3))
        return f"; worker {worker.index} was stuck for {busy:.1f} s and is restarted"

    # ------------------------------------------------------------------------------------------------ act
    def _budget(self, session: PlanningSession, request: P.ActRequest) -> float:
        """Seconds the planner may think: min(step budget, time_left * f * (1 - margin), max_step_seconds), where f
        is the decision's fraction of the time for the steps left: ``1 / steps_left``, or with the agent's schedule
        its weight over the weights of the steps left (``planner.agents.schedule.decision_fraction``)."""
        budgets = [self.settings.max_step_seconds]
        if session.step_seconds is not None:
            budgets.append(session.step_seconds)
        if request.time_left is not None:
            fraction = decision_fraction(session.schedule, request.steps_left)
            budgets.append(request.time_left * fraction * (1.0 - self.settings.margin))
        return min(budgets)

    def _act(self, session: PlanningSession, request: P.ActRequest) -> P.ActionReply:
        start = time.monotonic()
        info = session.instance.info
        if request.step != session.next_step:
            raise RequestError(f"step {request.step} is out of order: session {session.sid} expects step "
                               f"{session.next_step}", "step")
        state = P.state_vector(request.state, info.state_names, info.cardinality)
        budget = self._budget(session, request)
        wait = budget + self.settings.overrun_grace
        fallback = None
        try:
            self._ensure_agent(session)
            future = session.worker.submit("act", session.sid, state.tolist(), request.steps_left, start + budget,
                                           start + wait, self._fair, self.usage.of(session.client))
            future.add_done_callback(lambda done: self._charge(session.client, done))
            action, diagnostics, _ = future.result(timeout=max(0.0, wait - (time.monotonic() - start)))
        except FutureTimeout:
            action = info.default_action(state)  # noop, or the first legal action where noop is illegal
            fallback = (f"overrun: no decision within {wait:.3f} s (budget {budget:.3f} s); played "
                        f"{info.action_name(action)}")
            fallback += self._kill_if_stuck(session.worker)
            diagnostics = {"fallback": fallback}
        except (CommandFailed, WorkerDied, RequestError) as exc:
            trace = getattr(exc, "traceback", "")
            self.log("decision_failed", session=session.sid, step=request.step, agent=session.agent,
                     message=str(exc), traceback=trace)
            raise RequestError(f"planner {session.agent} failed at step {request.step} of session {session.sid}: "
                               f"{exc}", reason="planner") from None
        seconds = time.monotonic() - start
        session.next_step = request.step + 1
        self.log("decision", session=session.sid, step=request.step, action=int(action),
                 action_name=info.action_name(int(action)), seconds=round(seconds, 6),
                 budget=budget, value=diagnostics.get("value"), iterations=diagnostics.get("iterations"),
                 fallback=fallback)
        return P.ActionReply(session.sid, request.step, P.action_mapping(info.action_fluents, info.actions[action]),
                             int(action), seconds, P.json_safe(diagnostics))

    def _charge(self, client: str, done: Any) -> None:
        """Charge the CPU seconds of a finished decision (``done``, its future) to ``client``, also when the daemon
        stopped waiting for it (an overrun)."""
        if not done.cancelled() and done.exception() is None:
            self.usage.charge(client, done.result()[2])

    # ------------------------------------------------------------------------------------------ lifecycle
    def _drop(self, session: PlanningSession, why: str) -> None:
        key = session.instance.key
        with self._lock:
            self._sessions.pop(session.sid, None)
            current = session.worker.generation == session.worker_generation
            if current and not any(s.worker is session.worker and s.instance.key == key
                                   for s in self._sessions.values()):
                session.worker.loaded.discard(key)          # the worker releases it with its last session
        if session.worker.alive and current:
            session.worker.submit("drop", session.sid)
        self.log(why, session=session.sid, steps=session.next_step, client=session.client)

    def expire_idle(self, now: float | None = None) -> list[str]:
        """Drop usable sessions idle for longer than ``session_ttl``; returns their ids."""
        now = time.monotonic() if now is None else now
        with self._lock:
            stale = [s for s in self._sessions.values() if s.ready and now - s.last_used > self.settings.session_ttl]
        expired = []
        for session in stale:
            if session.lock.acquire(blocking=False):
                try:
                    self._drop(session, "expire")
                    expired.append(session.sid)
                finally:
                    session.lock.release()
        return expired

    @property
    def n_sessions(self) -> int:
        return len(self._sessions)
