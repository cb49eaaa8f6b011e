"""A pool of spawn-started planning processes with session affinity.

Each ``Worker`` is one process (``server.worker.worker_main``) behind a duplex pipe. Commands are sent with
``submit`` and answered through a ``concurrent.futures.Future``; a reader thread per worker resolves futures by
request id, so a caller that stops waiting (a planner that overran its deadline) simply abandons its future and the
late answer is dropped. A command that raised in the worker fails its future with ``CommandFailed`` (message and the
worker's traceback). A worker that dies fails its pending futures with ``WorkerDied``; ``Worker.ensure_alive`` spawns
a fresh process (its agents are gone: the daemon re-opens them).
"""

from __future__ import annotations

import itertools
import multiprocessing
import threading
import time
from concurrent.futures import Future
from typing import Any

from planner.errors import IPPCError
from server.worker import worker_main

_SPAWN = multiprocessing.get_context("spawn")


class WorkerDied(IPPCError, RuntimeError):
    """The worker process exited while a command was pending."""


class CommandFailed(IPPCError, RuntimeError):
    """A command raised in the worker: ``str()`` is ``"ExceptionType: message (file:line)"``, ``traceback`` the
    worker's formatted traceback."""

    def __init__(self, message: str, traceback: str = "") -> None:
        super().__init__(message)
        self.traceback = traceback


class Worker:
    """One planning process. ``loaded`` holds the hashes of the MDPs the daemon believes the process holds (a hint:
    the daemon resends an MDP the worker reports missing)."""

    def __init__(self, index: int, extra_agents: dict[str, str] | None = None, contended: Any = None) -> None:
        self.index = index
        self.extra_agents = dict(extra_agents or {})
        self.contended = contended
        self.generation = 0
        self.loaded: set[str] = set()
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._restart_lock = threading.Lock()
        self._start()

    def _start(self) -> None:
        parent, child = _SPAWN.Pipe(duplex=True)
        self._conn = parent
        self.process = _SPAWN.Process(target=worker_main, args=(child, self.extra_agents, self.contended),
                                      name=f"ippc-worker-{self.index}",
                                      daemon=True)
        self.process.start()
        child.close()
        self.loaded = set()
        self._pending: dict[int, tuple[Future, float]] = {}
        self._gone = threading.Event()      # set by this generation's reader when the pipe closes
        self._reader = threading.Thread(target=self._read, args=(parent, self.process, self._pending, self._gone),
                                        name=f"ippc-reader-{self.index}", daemon=True)
        self._reader.start()

    @property
    def alive(self) -> bool:
        """The process runs and its pipe is open (a process that just exited may not be reaped yet)."""
        return not self._gone.is_set() and self.process.is_alive()

    def submit(self, command: str, *args: Any) -> Future:
        """Send ``command(*args)`` to the process; the future gives its result or raises ``CommandFailed`` /
        ``WorkerDied``."""
        future: Future = Future()
        with self._lock:
            request_id = next(self._ids)
            self._pending[request_id] = (future, time.monotonic())
            try:
                self._conn.send((request_id, command, args))
            except (BrokenPipeError, OSError) as exc:
                self._pending.pop(request_id, None)
                future.set_exception(WorkerDied(f"worker {self.index} is gone ({exc})"))
        return future

    def _read(self, conn: Any, process: Any, pending: dict[int, tuple[Future, float]],
              gone: threading.Event) -> None:
        """Resolve the futures of one process generation (``pending`` is that generation's table)."""
        while True:
            try:
                request_id, ok, result = conn.recv()
            except (EOFError, OSError):
                break
            with self._lock:
                entry = pending.pop(request_id, None)
            if entry is None:
                continue
            future = entry[0]
            if ok:
                future.set_result(result)
            else:
                future.set_exception(CommandFailed(*result))
        gone.set()
        process.join(1.0)                   # reap it, so that the message can give its exit code
        with self._lock:
            left = [future for future, _ in pending.values()]
            pending.clear()
        for future in left:
            future.set_exception(WorkerDied(f"worker process {self.index} exited "
                                            f"(exit code {process.exitcode})"))

    def busy_seconds(self) -> float:
        """How long the oldest unanswered command has been waiting (0 when idle)."""
        with self._lock:
            oldest = min((sent for _, sent in self._pending.values()), default=None)
        return 0.0 if oldest is None else time.monotonic() - oldest

    def kill(self) -> None:
        """Kill a stuck process; its pending commands fail and ``ensure_alive`` starts a fresh one."""
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)

    def ensure_alive(self) -> None:
        """Replace a dead process by a fresh one (its agents and loaded MDPs are lost); once per death."""
        with self._restart_lock:
            if self.alive:
                return
            self.stop(timeout=1.0)
            self.generation += 1
            self._start()

    def request_stop(self) -> None:
        """Ask the process to exit once its current command is done (no waiting: if another thread is stuck sending
        to a busy process, the request is skipped and ``stop`` kills it)."""
        if self.process.is_alive() and self._lock.acquire(timeout=0.5):
            try:
                self._conn.send((-1, "stop", ()))
            except (BrokenPipeError, OSError):
                pass
            finally:
                self._lock.release()

    def stop(self, timeout: float) -> None:
        """Ask the process to exit, kill it if it has not after ``timeout`` seconds."""
        self.request_stop()
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(2.0)
        self._conn.close()


class WorkerPool:
    """``n`` workers (the daemon places sessions on them: ``server.core``). ``contended`` is a flag shared with every
    worker process (``multiprocessing.Value``): the daemon sets it while several clients are active, and only then
    does fair share lower a heavy client's priority (``server.fairshare.PriorityThreads``)."""

    def __init__(self, n: int, extra_agents: dict[str, str] | None = None) -> None:
        self.contended = _SPAWN.Value("b", 0, lock=False)
        self.workers = [Worker(i, extra_agents, self.contended) for i in range(n)]

    def stop(self, timeout: float) -> None:
        """Ask every worker to exit, wait up to ``timeout`` seconds for all of them together, kill the rest."""
        for worker in self.workers:
            worker.request_stop()
        end = time.monotonic() + timeout
        for worker in self.workers:
            worker.process.join(max(0.0, end - time.monotonic()))
        for worker in self.workers:
            worker.stop(0.0)
