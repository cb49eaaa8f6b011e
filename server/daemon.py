"""The planner daemon's Zenoh shell: one queryable, one liveliness token, a thread pool, signal handling.

Keys (``<id>`` is the planner id): requests go to ``ippc/planner/<id>/rpc`` or ``ippc/planner/<id>/rpc/<peer>`` (a
``get`` whose payload is one ``server.protocol`` request; the reply is one encoded reply; ``<peer>`` is the client's
identity with ``identity_from_key``, ignored otherwise), and ``ippc/planner/<id>/alive`` is the daemon's
liveliness token. Queries arrive on a FIFO channel, a loop thread hands each to a pool of request threads, and the
threads block on the worker and compiler processes (planning and compiling never run on Zenoh's threads nor in this
process). A request thread decodes the request; an ``open`` (which may wait for a compilation and for a worker to
build an agent) goes on to a pool of its own (``OPEN_THREADS``), so that however many opens wait, the acts, resets
and closes of open sessions never queue behind them. Request threads are daemon threads: the interpreter never waits
for one at exit.

Payload sizes: zenoh hands a query over only once its payload is complete; the daemon checks the delivered ``ZBytes``
before it is copied or decoded (``max_payload_bytes``, an error reply). Above ``RX_LIMIT_FACTOR`` times that, zenoh
itself drops the request before it reaches this process's Python side (``limit_message_sizes``): an ingress
``low_pass_filter`` on queries under ``ippc/planner/**`` (every oversized query is dropped, the client's ``get`` ends
at once with no reply) and ``transport/link/rx/max_message_size`` (the client's ``get`` times out). Measured with
eclipse-zenoh 1.10.2 on loopback (4 MiB limit, one link): the receive limit drops the first oversized message of a
link and every later one of 16 or 32 MiB, but lets later ones of 5-8 MiB through, reassembled in full (the daemon's
peak memory grew by 20 MiB), for the filter to drop; so zenoh buffers about twice the limit per message at most, and
none of it reaches this process's Python side.

Shutdown on SIGINT/SIGTERM: the token is withdrawn and new requests get an error reply; in-flight steps get
``shutdown_grace`` seconds to finish; then compilations are killed, the workers get one second to exit and are
killed, the queryable and Zenoh close, exit status 0: the daemon is gone a few seconds after the grace period,
whatever its requests were doing, and no child process outlives it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

from server import protocol as P
from server.config import KEY_PREFIX, ConfigError, DaemonSettings, identity_of_key, key_of, zenoh_message
from server.core import JsonLog, PlannerCore
from server.pool import WorkerPool

READY = "IPPC-PLANNER-READY"
OPEN_THREADS = 8
_QUEUE = 4096
RX_LIMIT_FACTOR = 4
_MiB = 2**20


def _check_default_agent(settings: DaemonSettings) -> None:
    from planner.agents import REGISTRY, agent_class
    from planner.agents.base import resolve_options

    REGISTRY.update(settings.agents)
    resolve_options(agent_class(settings.agent), settings.options)  # bad default options fail before READY


def serve(settings: DaemonSettings, zenoh_config: Any, *, log_stream: TextIO | None = None,
          ready_stream: TextIO | None = None) -> int:
    """Run the daemon until SIGINT/SIGTERM; prints ``IPPC-PLANNER-READY <id> <endpoints>`` once serving."""
    import zenoh

    _check_default_agent(settings)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        log_file = open(settings.log_file, "a") if settings.log_file else None  # noqa: SIM115 -- closed below
    except OSError as exc:
        raise ConfigError(f"cannot open the log file {settings.log_file}: {exc.strerror}") from None
    log = JsonLog(log_file or log_stream or sys.stderr)
    limit_message_sizes(zenoh_config, settings.max_payload_bytes)
    pool = WorkerPool(settings.workers, settings.agents)        # spawn before zenoh.open, as the notes advise
    requests = RequestThreads(max(8, 4 * settings.workers + 16))
    opens = RequestThreads(OPEN_THREADS, "ippc-open")
    core: PlannerCore | None = None
    try:
        core = PlannerCore(settings, pool, log)
        core.compiler.prestart()
        try:
            session = zenoh.open(zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot start the daemon's zenoh session: {zenoh_message(exc)}") from None
        with session:
            queryable = session.declare_queryable(key_of(settings.planner_id, "rpc/**"),   # rpc and rpc/<peer>
                                                  zenoh.handlers.FifoChannel(_QUEUE))
            token = session.liveliness().declare_token(key_of(settings.planner_id, "alive"))
            loop = threading.Thread(target=_query_loop, args=(queryable, requests, opens, core), daemon=True,
                                    name="ippc-queries")
            loop.start()
            reaper = threading.Thread(target=_reap, args=(core, stop), daemon=True, name="ippc-reaper")
            reaper.start()
            endpoints = zenoh_config.get_json("listen/endpoints")
            log("ready", planner=settings.planner_id, agent=settings.agent, workers=settings.workers,
                listen=endpoints)
            print(f"{READY} {settings.planner_id} {endpoints}", file=ready_stream or sys.stdout, flush=True)
            while not stop.wait(0.2):
                pass
            log("shutdown", planner=settings.planner_id, sessions=core.n_sessions)
            core.accepting = False
            token.undeclare()
            finished = core.wait_idle(settings.shutdown_grace)
            core.close()                        # compilations are killed: their requests fail now
            pool.stop(timeout=1.0)              # abandoned steps fail now, so their threads reply and end
            replied = core.wait_idle(1.0)
            requests.stop()
            opens.stop()
            queryable.undeclare()
            loop.join(2.0)
            log("stopped", planner=settings.planner_id, in_flight_finished=finished, all_replied=replied)
    finally:
        if core is not None:
            core.close()
        pool.stop(timeout=1.0)
        requests.stop()
        opens.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if log_file:
            log_file.close()
    return 0


def limit_message_sizes(zenoh_config: Any, max_payload_bytes: int) -> None:
    """Let zenoh drop requests over ``RX_LIMIT_FACTOR * max_payload_bytes`` (at least 1 MiB) before they reach the
    daemon: the receive limit, unless the config file sets one, and an ingress ``low_pass_filter`` on queries under
    ``ippc/planner/**``, after the config file's own filters (see the module docstring)."""
    limit = max(_MiB, RX_LIMIT_FACTOR * max_payload_bytes)
    key = "transport/link/rx/max_message_size"
    default = json.loads(type(zenoh_config)().get_json(key))
    if json.loads(zenoh_config.get_json(key)) == default:
        zenoh_config.insert_json5(key, str(limit))
    filters = json.loads(zenoh_config.get_json("low_pass_filter")) or []
    filters.append({"id": "ippc-requests", "flows": ["ingress"], "messages": ["query"],
                    "key_exprs": [f"{KEY_PREFIX}/**"], "size_limit": limit})
    zenoh_config.insert_json5("low_pass_filter", json.dumps(filters))


class RequestThreads:
    """``n`` daemon threads running the calls put on a queue (``put``); ``stop`` ends them without waiting for the
    ones still busy (they are daemon threads: a request stuck on a dead process never holds up the exit). After
    ``stop``, ``put`` runs the call at once (it finalizes its query with the shutting-down reply)."""

    def __init__(self, n: int, name: str = "ippc-req") -> None:
        self._queue: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._serve, daemon=True, name=f"{name}-{i}") for i in range(n)]
        self._stopped = False
        for thread in self._threads:
            thread.start()

    def put(self, call: Callable[[], None]) -> None:
        if self._stopped:
            call()
        else:
            self._queue.put(call)

    def _serve(self) -> None:
        while (call := self._queue.get()) is not None:
            call()

    def stop(self) -> None:
        if not self._stopped:
            self._stopped = True
            for _ in self._threads:
                self._queue.put(None)


def _query_loop(queryable: Any, requests: RequestThreads, opens: RequestThreads, core: PlannerCore) -> None:
    """Hand every query to the request threads; ends when the queryable is undeclared or the session closes."""
    for query in queryable.handler:
        requests.put(functools.partial(_answer, query, core, opens))


def _answer(query: Any, core: PlannerCore, opens: RequestThreads) -> None:
    """Decode ``query`` (its size checked first, before it is copied) and answer it, an open on ``opens``."""
    size = 0 if query.payload is None else len(query.payload)
    if size > core.settings.max_payload_bytes:          # before the payload is copied or decoded
        _reply(query, core, core.refuse(f"payload of {size} bytes exceeds the limit of "
                                        f"{core.settings.max_payload_bytes} bytes (max_payload_bytes)"))
        return
    identity = identity_of_key(str(query.key_expr))
    if core.settings.identity_from_key and identity is None:
        _reply(query, core, core.refuse(f"this daemon counts clients by their key: send requests to "
                                        f"{key_of(core.settings.planner_id, 'rpc')}/<your user name> "
                                        "(setting identity_from_key)", "key", reason="request"))
        return
    request = core.decode(query.payload.to_bytes() if query.payload is not None else b"")
    if isinstance(request, bytes):
        _reply(query, core, request)
    elif isinstance(request, P.OpenRequest):
        if core.settings.identity_from_key:         # the key access control let it query, not the name it chose
            request = dataclasses.replace(request, client=identity)
        opens.put(functools.partial(_serve_open, query, core, request))
    else:
        _reply(query, core, core.serve(request))


def _serve_open(query: Any, core: PlannerCore, request: P.OpenRequest) -> None:
    _reply(query, core, core.serve(request))


def _reply(query: Any, core: PlannerCore, reply: bytes) -> None:
    """Send ``reply`` and finalize ``query``."""
    with query:
        try:
            query.reply(query.key_expr, reply)
        except Exception as exc:  # noqa: BLE001 -- the client may have gone; keep serving
            core.log("reply_failed", message=f"{type(exc).__name__}: {exc}")


def _reap(core: PlannerCore, stop: threading.Event) -> None:
    """Expire idle sessions every ``min(ttl / 4, 30)`` seconds."""
    period = min(core.settings.session_ttl / 4.0, 30.0)
    while not stop.wait(period):
        core.expire_idle(time.monotonic())
