"""The planner daemon's Zenoh shell: one queryable, one liveliness token, a thread pool, signal handling.

Keys (``<id>`` is the planner id): requests go to ``ippc/planner/<id>/rpc`` (a ``get`` whose payload is one
``server.protocol`` request; the reply is one encoded reply), and ``ippc/planner/<id>/alive`` is the daemon's
liveliness token. Queries arrive on a FIFO channel, a loop thread hands each to a thread pool, and the threads
block on the worker processes (planning never runs on Zenoh's threads nor in this process).

Shutdown on SIGINT/SIGTERM: the token is withdrawn and new requests get an error reply; in-flight steps get
``shutdown_grace`` seconds to finish; then the workers stop (abandoned steps fail), Zenoh closes, exit status 0.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TextIO

from server.config import ConfigError, DaemonSettings, key_of, zenoh_message
from server.core import JsonLog, PlannerCore
from server.pool import WorkerPool

READY = "IPPC-PLANNER-READY"
_QUEUE = 4096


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
    pool = WorkerPool(settings.workers, settings.agents)        # spawn before zenoh.open, as the notes advise
    executor = ThreadPoolExecutor(max_workers=max(8, 4 * settings.workers + 16), thread_name_prefix="ippc-req")
    try:
        core = PlannerCore(settings, pool, log)
        try:
            session = zenoh.open(zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot start the daemon's zenoh session: {zenoh_message(exc)}") from None
        with session:
            queryable = session.declare_queryable(key_of(settings.planner_id, "rpc"),
                                                  zenoh.handlers.FifoChannel(_QUEUE))
            token = session.liveliness().declare_token(key_of(settings.planner_id, "alive"))
            loop = threading.Thread(target=_query_loop, args=(queryable, executor, core), daemon=True,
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
            pool.stop(timeout=1.0)              # abandoned steps fail now, so their threads reply and end
            executor.shutdown(wait=True, cancel_futures=True)
            queryable.undeclare()
            loop.join(2.0)
            log("stopped", planner=settings.planner_id, in_flight_finished=finished)
    finally:
        pool.stop(timeout=1.0)
        executor.shutdown(wait=False, cancel_futures=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if log_file:
            log_file.close()
    return 0


def _query_loop(queryable: Any, executor: ThreadPoolExecutor, core: PlannerCore) -> None:
    """Hand every query to the thread pool; ends when the queryable is undeclared or the session closes."""
    for query in queryable.handler:
        try:
            executor.submit(_answer, query, core)
        except RuntimeError:            # executor shut down: answer here so the query is finalized
            _answer(query, core)


def _answer(query: Any, core: PlannerCore) -> None:
    with query:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        reply = core.handle(payload)
        try:
            query.reply(query.key_expr, reply)
        except Exception as exc:  # noqa: BLE001 -- the client may have gone; keep serving
            core.log("reply_failed", message=f"{type(exc).__name__}: {exc}")


def _reap(core: PlannerCore, stop: threading.Event) -> None:
    """Expire idle sessions every ``min(ttl / 4, 30)`` seconds."""
    period = min(core.settings.session_ttl / 4.0, 30.0)
    while not stop.wait(period):
        core.expire_idle(time.monotonic())
