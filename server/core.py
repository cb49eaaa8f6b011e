"""The daemon's request handling, independent of Zenoh: sessions, the compile cache, deadlines and fallbacks.

``PlannerCore.handle(payload) -> bytes`` turns one request into one reply and never raises: malformed input,
unknown sessions and failing planners all become replies (an ``error`` reply, or a noop ``action`` reply whose
``diagnostics["fallback"]`` says why the planner's own answer was not used). Planning runs in the worker pool.
"""

from __future__ import annotations

import hashlib
import io
import json
import secrets
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import IO, Any

from planner.errors import IPPCError
from planner.mdp import FactoredMDP
from server import protocol as P
from server.config import DaemonSettings
from server.pool import Worker, WorkerDied, WorkerPool


class RequestError(IPPCError):
    """A request cannot be served; becomes an ``error`` reply naming ``field``."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


@dataclass
class CompiledInstance:
    """One cached MDP: ``npz`` is its ``FactoredMDP.save`` bytes, sent once to each worker that needs it."""

    key: str
    mdp: FactoredMDP
    npz: bytes


@dataclass
class PlanningSession:
    """A client's session: its agent lives in ``worker`` (opened at ``worker_generation``)."""

    sid: str
    instance: CompiledInstance
    agent: str
    options: dict[str, Any]
    step_seconds: float | None
    worker: Worker
    worker_generation: int
    seed: int | None = None
    next_step: int = 0
    last_used: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)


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


def text_key(domain_text: str, instance_text: str) -> str:
    """The content hash of an RDDL pair: sha256 over both texts, separated by a NUL."""
    return hashlib.sha256(domain_text.encode() + b"\0" + instance_text.encode()).hexdigest()


def compile_texts(domain_text: str, instance_text: str, source: str) -> FactoredMDP:
    """Compile an RDDL domain + instance pair with the project's compiler (errors name ``source``)."""
    from planner.rddl import compile_text

    return compile_text(domain_text, instance_text, source)


class PlannerCore:
    """Sessions and request dispatch for one daemon (``planner_id``), on top of a ``WorkerPool``."""

    def __init__(self, settings: DaemonSettings, pool: WorkerPool, log: JsonLog | None = None,
                 compile_fn: Callable[[str, str, str], FactoredMDP] = compile_texts) -> None:
        self.settings = settings
        self._compile = compile_fn
        self.pool = pool
        self.log = log or JsonLog(sys.stderr)
        self.accepting = True
        self.compiles = 0
        self._sessions: dict[str, PlanningSession] = {}
        self._instances: dict[str, CompiledInstance] = {}
        self._named: dict[str, CompiledInstance] = {}
        self._lock = threading.Lock()
        self._instance_locks: dict[str, threading.Lock] = {}
        self._inflight = 0
        self._idle = threading.Condition(self._lock)
        for path in settings.mdp_files:
            mdp = FactoredMDP.load(path)            # errors name the file
            with open(path, "rb") as fh:
                data = fh.read()
            self._named[mdp.name] = CompiledInstance(hashlib.sha256(data).hexdigest(), mdp, data)

    # ------------------------------------------------------------------------------------------ entry point
    def handle(self, payload: bytes) -> bytes:
        """Serve one request; always returns an encoded reply."""
        with self._lock:
            self._inflight += 1
        try:
            if not self.accepting:
                raise RequestError(f"planner {self.settings.planner_id} is shutting down")
            request = P.decode_request(payload, self.settings.max_payload_bytes)
            reply = self._dispatch(request)
        except (P.ProtocolError, RequestError) as exc:
            reply = P.ErrorReply(str(exc), exc.field)
            self.log("error", message=str(exc), field=exc.field)
        except Exception as exc:  # noqa: BLE001 -- the daemon keeps serving whatever happens
            self.log("internal_error", message=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            reply = P.ErrorReply(f"internal error in planner {self.settings.planner_id}: {type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                self._inflight -= 1
                self._idle.notify_all()
        return P.encode(reply)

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

    def _dispatch(self, request: P.Request) -> P.Reply:
        if isinstance(request, P.StatusRequest):
            return P.StatusReply(self.settings.planner_id, self.settings.agent, len(self.pool.workers),
                                 len(self._sessions), self.compiles)
        if isinstance(request, P.OpenRequest):
            return self._open(request)
        session = self._session(request.session)
        with session.lock:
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

    def _session(self, sid: str) -> PlanningSession:
        with self._lock:
            session = self._sessions.get(sid)
        if session is None:
            raise RequestError(f"unknown session {sid!r} on planner {self.settings.planner_id} "
                               "(closed, expired, or opened on another daemon)", "session")
        return session

    # ----------------------------------------------------------------------------------------------- open
    def _instance(self, request: P.OpenRequest) -> CompiledInstance:
        if request.instance is not None:
            if request.instance in self._named:
                return self._named[request.instance]
            from planner.rddl import catalog

            try:
                files = catalog.find(request.instance)
            except catalog.UnknownInstanceError as exc:
                raise RequestError(str(exc), "instance") from None
            domain_text, instance_text = files.domain_path.read_text(), files.instance_path.read_text()
        else:
            domain_text, instance_text = request.domain_text or "", request.instance_text or ""
        key = text_key(domain_text, instance_text)
        with self._lock:
            lock = self._instance_locks.setdefault(key, threading.Lock())
        with lock:
            if key not in self._instances:
                try:
                    mdp = self._compile(domain_text, instance_text, request.instance or "<open request>")
                except Exception as exc:  # noqa: BLE001 -- RDDLError and friends go back to the client
                    raise RequestError(f"cannot compile the instance: {type(exc).__name__}: {exc}",
                                       "instance" if request.instance else "instance_text") from None
                buf = io.BytesIO()
                mdp.save(buf)
                self._instances[key] = CompiledInstance(key, mdp, buf.getvalue())
                self.compiles += 1
                self.log("compiled", instance=mdp.name, key=key[:16], states=mdp.n_states, actions=mdp.n_actions)
            return self._instances[key]

    def _open(self, request: P.OpenRequest) -> P.OpenedReply:
        with self._lock:
            if len(self._sessions) >= self.settings.max_sessions:
                raise RequestError(f"planner {self.settings.planner_id} already has {len(self._sessions)} sessions "
                                   f"(max_sessions {self.settings.max_sessions})")
        instance = self._instance(request)
        agent = request.agent or self.settings.agent
        options = {**(self.settings.options if agent == self.settings.agent else {}), **request.options}
        with self._lock:
            load: dict[int, int] = {}
            for s in self._sessions.values():
                load[s.worker.index] = load.get(s.worker.index, 0) + 1
            worker = self.pool.least_loaded(load)
        session = PlanningSession(secrets.token_hex(8), instance, agent, options, request.step_seconds
                                  or self.settings.step_seconds, worker, worker.generation, request.seed)
        resolved = self._open_agent(session)
        self._call(worker, "reset", session.sid, request.seed)
        with self._lock:
            self._sessions[session.sid] = session
        mdp = instance.mdp
        self.log("open", session=session.sid, instance=mdp.name, agent=agent, options=resolved,
                 worker=worker.index, client=request.client)
        return P.OpenedReply(session.sid, self.settings.planner_id, mdp.name, list(mdp.state_names),
                             [int(c) for c in mdp.cardinality], list(mdp.action_fluents), mdp.horizon, agent,
                             resolved)

    def _open_agent(self, session: PlanningSession) -> dict[str, Any]:
        worker, instance = session.worker, session.instance
        worker.ensure_alive()
        npz = None if instance.key in worker.loaded else instance.npz
        try:
            resolved = self._call(worker, "open", session.sid, instance.key, npz, session.agent, session.options)
        except RequestError as exc:
            unknown_agent = str(exc).startswith("AgentError: unknown agent")
            raise RequestError(str(exc), "agent" if unknown_agent else "options") from None
        worker.loaded.add(instance.key)
        session.worker_generation = worker.generation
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
                               f"{self.settings.max_step_seconds} s{self._kill_if_stuck(worker)}") from None
        except (RuntimeError, WorkerDied) as exc:
            raise RequestError(str(exc)) from None

    def _kill_if_stuck(self, worker: Worker) -> str:
        """Kill ``worker`` if one command has kept it busy for over ``max_step_seconds``; returns a remark."""
        busy = worker.busy_seconds()
        if busy < self.settings.max_step_seconds:
            return ""
        worker.kill()
        self.log("worker_killed", worker=worker.index, busy_seconds=round(busy, 3))
        return f"; worker {worker.index} was stuck for {busy:.1f} s and is restarted"

    # ------------------------------------------------------------------------------------------------ act
    def _budget(self, session: PlanningSession, request: P.ActRequest) -> float | None:
        """Seconds the planner may think: min(step budget, time_left / steps_left * (1 - margin))."""
        budgets = []
        if session.step_seconds is not None:
            budgets.append(session.step_seconds)
        if request.time_left is not None:
            budgets.append(request.time_left / request.steps_left * (1.0 - self.settings.margin))
        return min(budgets) if budgets else None

    def _act(self, session: PlanningSession, request: P.ActRequest) -> P.ActionReply:
        start = time.monotonic()
        mdp = session.instance.mdp
        if request.step != session.next_step:
            raise RequestError(f"step {request.step} is out of order: session {session.sid} expects step "
                               f"{session.next_step}", "step")
        state = P.state_vector(request.state, mdp.state_names, mdp.cardinality)
        budget = self._budget(session, request)
        deadline = None if budget is None else start + budget
        wait = self.settings.max_step_seconds if budget is None else budget + self.settings.overrun_grace
        fallback = None
        diagnostics: dict[str, Any] = {}
        action = 0
        try:
            self._ensure_agent(session)
            future = session.worker.submit("act", session.sid, state.tolist(), request.steps_left, deadline,
                                           start + wait)
            action, diagnostics = future.result(timeout=max(0.0, wait - (time.monotonic() - start)))
        except FutureTimeout:
            fallback = f"overrun: no decision within {wait:.3f} s (budget {budget}); played noop"
            fallback += self._kill_if_stuck(session.worker)
        except (RuntimeError, WorkerDied, RequestError) as exc:
            fallback = f"planner failed: {exc}; played noop"
        if fallback is not None:
            action, diagnostics = 0, {"fallback": fallback}
        seconds = time.monotonic() - start
        session.next_step = request.step + 1
        self.log("decision", session=session.sid, step=request.step, action=int(action),
                 action_name=mdp.action_name(int(action)), seconds=round(seconds, 6),
                 budget=budget, value=diagnostics.get("value"), iterations=diagnostics.get("iterations"),
                 fallback=fallback)
        return P.ActionReply(session.sid, request.step, P.action_mapping(mdp.action_fluents, mdp.actions[action]),
                             int(action), seconds, P.json_safe(diagnostics))

    # ------------------------------------------------------------------------------------------ lifecycle
    def _drop(self, session: PlanningSession, why: str) -> None:
        with self._lock:
            self._sessions.pop(session.sid, None)
        if session.worker.alive and session.worker.generation == session.worker_generation:
            session.worker.submit("drop", session.sid)
        self.log(why, session=session.sid, steps=session.next_step)

    def expire_idle(self, now: float | None = None) -> list[str]:
        """Drop sessions idle for longer than ``session_ttl``; returns their ids."""
        now = time.monotonic() if now is None else now
        with self._lock:
            stale = [s for s in self._sessions.values() if now - s.last_used > self.settings.session_ttl]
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

