"""Compilation of RDDL sent by clients, in separate killable processes, and the bounded cache of compiled instances.

A compilation runs in a spawn-started compiler process (``compiler_main``), never in the daemon: the daemon's
memory and threads stay out of its reach. Each compiler process serves one compilation at a time (at most
``max_compiles`` processes), under the limits of ``DaemonSettings``:

* objects, ground fluents and table entries: ``planner.rddl.limits``, checked before the work they bound;
* memory: the address-space limit (``RLIMIT_AS``) of the process during the compilation (``compile_memory_mb``);
* time: the process is killed after ``compile_seconds``;
* the client's patience: every request waiting for a compilation has a deadline (its ``timeout``); when the last one
  has given up, the compilation is interrupted (``CANCEL_SIGNAL``) and the process kept for the next one, or
  killed if it does not stop within ``CANCEL_GRACE`` seconds. ``close`` (daemon shutdown) kills every compiler
  process at once.

A compiler process runs at the lowest priority (``DaemonSettings.compile_priority``: niceness 19, ``SCHED_IDLE``
with ``fair_idle``), so that planning, which answers clients, goes first; its process is a scheduling group of its
own whose niceness is that of the fair-share priority of the client whose request started the compilation
(``server.fairshare``: under autogroup scheduling the group's niceness, not the thread's, sets its share of a busy
machine). It is reused for the next
compilation unless it was killed, hit a compiler bug, ran out of memory or grew past half the memory limit: starting
one costs about a CPU second (imports, parser tables), which a client that sends RDDL and gives up, or RDDL that is
refused, would otherwise make the daemon's machine spend again and again. Errors are classified: bad
RDDL and exceeded limits go back to the client (``RequestError`` with reason ``request`` / ``limit``); any other
exception is a compiler bug, logged with its traceback and reported as an ``internal`` error.

The cache maps the content hash of an RDDL pair to its ``CompiledInstance``; entries holding the same compiled MDP
(texts that differ only in comments) share one copy. It is bounded by ``compile_cache_entries`` and
``compile_cache_mb`` and evicts the least recently used entries first; sessions keep their own reference, so an
evicted instance lives as long as its sessions do. The daemon keeps only what it needs to serve requests
(``InstanceInfo``) and the ``FactoredMDP.save`` bytes it sends to workers, never the unpacked tables.

The CPU seconds a compiler process spends on a compilation (answered, cancelled or killed) are charged to the client
whose request started it (``charge``, the daemon's fair-share usage): a client that sends RDDL to compile is as heavy
as one that plans, and its planning goes down in priority with it (``server.fairshare``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import multiprocessing
import os
import resource
import signal
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

from planner.mdp import FactoredMDP, Legality, action_label, default_action_of
from planner.rddl.limits import CompileLimits
from server.config import DaemonSettings
from server.errors import RequestError
from server.fairshare import LOWEST, GroupNiceness, Priority, set_thread_priority
from server.process import exit_with_parent, own_scheduling_group

_SPAWN = multiprocessing.get_context("spawn")
STARTUP_SECONDS = 120.0          # a compiler process imports the RDDL front end and builds the parser tables
COMPILE_FUNCTION = "planner.rddl:compile_text"
CANCEL_SIGNAL = signal.SIGUSR1   # interrupts a compilation; the compiler process stays for the next one
_TICK = os.sysconf("SC_CLK_TCK")
CANCEL_GRACE = 2.0               # seconds a cancelled compilation may take to stop before its process is killed


def text_key(domain_rddl: bytes, instance_rddl: bytes) -> str:
    """The content hash of an RDDL pair (UTF-8 bytes): sha256 over both, separated by a NUL."""
    digest = hashlib.sha256(domain_rddl)        # hashlib releases the GIL while it hashes large inputs
    digest.update(b"\0")
    digest.update(instance_rddl)
    return digest.hexdigest()


@dataclass(frozen=True)
class InstanceInfo:
    """What the daemon needs of a compiled MDP to check states and name actions: ``actions`` is the
    ``(N_a, n_action_fluents)`` bool array of ``FactoredMDP.actions``; ``value_names`` is ``FactoredMDP.value_names``
    (``()`` when no variable has named values)."""

    name: str
    state_names: tuple[str, ...]
    cardinality: tuple[int, ...]
    action_fluents: tuple[str, ...]
    actions: np.ndarray
    horizon: int
    legality: tuple[Legality, ...] = ()
    value_names: tuple[tuple[str, ...], ...] = ()

    @classmethod
    def of(cls, mdp: FactoredMDP) -> InstanceInfo:
        return cls(mdp.name, tuple(mdp.state_names), tuple(int(c) for c in mdp.cardinality),
                   tuple(mdp.action_fluents), np.asarray(mdp.actions, dtype=bool), int(mdp.horizon), mdp.legality,
                   mdp.value_names)

    def default_action(self, state: np.ndarray) -> int:
        """Noop where it is legal in ``state`` (n,), else the first legal action (``FactoredMDP.default_action``)."""
        return default_action_of(self.legality, self.n_actions, state)

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> int:
        return int(self.actions.shape[0])

    def action_name(self, index: int) -> str:
        return action_label(self.action_fluents, self.actions[index])


@dataclass(frozen=True)
class CompiledInstance:
    """One compiled MDP: ``key`` is the sha256 of ``npz`` (its ``FactoredMDP.save`` bytes, sent once to each worker
    that needs it)."""

    key: str
    info: InstanceInfo
    npz: bytes

    @property
    def nbytes(self) -> int:
        names = self.info.state_names + self.info.action_fluents
        return len(self.npz) + self.info.actions.nbytes + sum(map(len, names))

    @classmethod
    def of_file(cls, path: str) -> CompiledInstance:
        """The instance of a ``FactoredMDP.save`` file (loaded to check it: ``MDPError`` names the file)."""
        mdp = FactoredMDP.load(path)
        with open(path, "rb") as fh:
            npz = fh.read()
        return cls(hashlib.sha256(npz).hexdigest(), InstanceInfo.of(mdp), npz)


# ------------------------------------------------------------------------------------------- compiler process
def _address_space_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def compiler_main(conn: Connection, target: str = COMPILE_FUNCTION, priority: Priority = LOWEST) -> None:
    """Compile the jobs ``(domain_rddl, instance_rddl, source, limits, memory_mb, niceness)`` read from ``conn``
    (the RDDL as the client sent it: UTF-8 bytes, decoded here) with ``target`` (``"module:function"`` with the
    signature of ``planner.rddl.compile_text``); answer ``(reply, stays)`` where ``reply`` is ``("ok", npz_bytes,
    InstanceInfo)``, ``("rddl", message)``, ``("limit", message)``, ``("bug", message, traceback)`` or
    ``("cancelled",)`` (SIGUSR1 during a compilation: the daemon cancels it, and the process stays for the next one)
    and ``stays`` says whether the process serves another job: it exits after a compiler bug, after running out of
    memory, or when its address space passed half the memory limit. Sends ``("ready",)`` once the parser is built;
    exits on EOF. The process compiles at ``priority``, its scheduling group (a session of its own) at each job's
    ``niceness`` (``server.fairshare.GroupNiceness``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the daemon decides when compilers stop
    compiling = False

    def cancel(*_: Any) -> None:
        if compiling:
            raise _Cancelled

    signal.signal(CANCEL_SIGNAL, cancel)
    exit_with_parent()
    own_scheduling_group()
    set_thread_priority(threading.get_native_id(), priority)       # the main thread, which compiles
    group = GroupNiceness()                                         # this process is a group of its own
    import importlib

    from planner.errors import IPPCError
    from planner.rddl.limits import CompileLimitError
    from planner.rddl.parse import warm_up

    module, function = target.split(":")
    compile_text = getattr(importlib.import_module(module), function)
    warm_up()
    conn.send(("ready",))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    while True:
        try:
            domain_rddl, instance_rddl, source, limits, memory_mb, niceness = conn.recv()
        except (EOFError, OSError):
            return
        group.want(niceness)
        wanted = memory_mb * 2**20
        resource.setrlimit(resource.RLIMIT_AS, (wanted if hard == resource.RLIM_INFINITY else min(wanted, hard), hard))
        recycle = False
        try:
            compiling = True
            mdp = compile_text(_text(domain_rddl, "domain"), _text(instance_rddl, "instance"), source, limits)
            buf = io.BytesIO()
            mdp.save(buf)
            reply: tuple[Any, ...] = ("ok", buf.getvalue(), InstanceInfo.of(mdp))
            del mdp
            compiling = False
        except _Cancelled:
            reply = ("cancelled",)
        except CompileLimitError as exc:
            reply = ("limit", str(exc))
        except MemoryError:
            reply, recycle = ("limit", f"compiling {source} needs more than {memory_mb} MiB of memory"), True
        except IPPCError as exc:
            reply = ("rddl", str(exc))
        except Exception as exc:  # noqa: BLE001 -- a compiler bug (RecursionError, ...): reported with its traceback
            reply, recycle = ("bug", f"{type(exc).__name__}: {exc}"[:2000], traceback.format_exc()[-20000:]), True
        finally:
            compiling = False
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
        stays = not recycle and _address_space_mb() <= memory_mb / 2
        try:
            conn.send((reply, stays))
        except (BrokenPipeError, OSError):
            return
        if not stays:
            return


class _Cancelled(BaseException):
    """Raised in a compiler process by ``CANCEL_SIGNAL`` during a compilation (a ``BaseException``: the compiler's
    own ``except Exception`` clauses do not catch it)."""


def _text(rddl: bytes, which: str) -> str:
    """``rddl`` decoded from UTF-8; ``IPPCError`` (bad RDDL, the client's) naming the byte if it is not UTF-8."""
    from planner.errors import IPPCError

    try:
        return rddl.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise IPPCError(f"the {which} RDDL is not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def compile_limits(settings: DaemonSettings) -> CompileLimits:
    """The ``planner.rddl.limits`` of ``settings``, each named by its setting."""
    return CompileLimits(settings.compile_max_objects, settings.compile_max_fluents,
                         settings.compile_max_table_entries,
                         names=(("objects", "compile_max_objects"), ("fluents", "compile_max_fluents"),
                                ("table_entries", "compile_max_table_entries")))


class _Compiler:
    """One compiler process and the daemon's end of its pipe."""

    def __init__(self, target: str, priority: Priority) -> None:
        parent, child = _SPAWN.Pipe(duplex=True)
        self.conn = parent
        self.process = _SPAWN.Process(target=compiler_main, args=(child, target, priority), name="ippc-compiler",
                                      daemon=True)
        self.process.start()
        child.close()
        self.ready = False
        self.stays = False          # the process said it serves another job after its last answer

    def interrupt(self) -> None:
        """Send ``CANCEL_SIGNAL``: a running compilation stops and answers ``("cancelled",)``."""
        if self.process.pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.process.pid, CANCEL_SIGNAL)

    def wait(self, seconds: float) -> bool:
        """True once the pipe has a message or the process ended (EOF to read), False after ``seconds``."""
        return bool(wait([self.conn, self.process.sentinel], max(0.0, seconds)))

    def cpu_seconds(self) -> float:
        """The process's CPU seconds so far (user + system, ``/proc``; 0 where it cannot be read)."""
        try:
            stat = Path(f"/proc/{self.process.pid}/stat").read_text()
        except OSError:
            return 0.0
        fields = stat[stat.rindex(")") + 2:].split()
        return (int(fields[11]) + int(fields[12])) / _TICK

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5.0)
        self.conn.close()


class _Job:
    """One compilation, shared by the requests waiting for it; cancelled when the last of them gives up."""

    def __init__(self, key: str, texts: tuple[bytes, bytes], source: str, field: str) -> None:
        self.key, self.texts, self.source, self.field = key, texts, source, field
        self.waiters = 0
        self.cancelled: str | None = None           # why the job was cancelled
        self.done = threading.Event()
        self.result: CompiledInstance | None = None
        self.error: RequestError | None = None
        self.compiler: _Compiler | None = None
        self.sent = False                           # the job went to the compiler process
        self.client: str | None = None              # whose request started it (charged its CPU)
        self.niceness = 0                           # of the compiler process's group during the job
        self.cpu_at_start = 0.0                     # the compiler process's CPU seconds when the job was sent
        self.charged = False
        self.answered = False                       # ... and the process answered it


class CompileService:
    """The daemon's compilations and compile cache (module docstring). ``log(event, **fields)`` records events;
    ``compile_function`` is what the compiler processes run (tests substitute misbehaving compilers);
    ``charge(client, cpu_seconds)`` is told the CPU seconds of each compilation (module docstring). The limits and
    bounds are read from ``settings`` at each compilation."""

    def __init__(self, settings: DaemonSettings, log: Callable[..., None],
                 compile_function: str = COMPILE_FUNCTION,
                 charge: Callable[[str, float], Any] | None = None) -> None:
        self.settings = settings
        self.log = log
        self.charge = charge
        self.compile_function = compile_function
        self.compiles = 0
        self._lock = threading.Lock()
        self._slots = threading.Condition(self._lock)
        self._busy = 0
        self._idle: list[_Compiler] = []
        self._jobs: dict[str, _Job] = {}
        self._cache: OrderedDict[str, CompiledInstance] = OrderedDict()
        self._closed = False

    # ----------------------------------------------------------------------------------------------- cache
    @property
    def cached(self) -> tuple[int, int]:
        """(entries, bytes) of the cache; entries sharing one compiled MDP count its bytes once."""
        with self._lock:
            return len(self._cache), self._cache_bytes()

    def _cache_bytes(self) -> int:
        return sum(inst.nbytes for inst in {id(i): i for i in self._cache.values()}.values())

    def _store(self, key: str, instance: CompiledInstance) -> CompiledInstance:
        """Cache ``instance`` under text ``key`` (sharing an equal cached MDP), evict LRU entries beyond the bounds."""
        with self._lock:
            same = next((i for i in self._cache.values() if i.key == instance.key), None)
            instance = same or instance
            self._cache[key] = instance
            self._cache.move_to_end(key)
            limit_bytes = self.settings.compile_cache_mb * 2**20
            while len(self._cache) > self.settings.compile_cache_entries or \
                    (len(self._cache) > 1 and self._cache_bytes() > limit_bytes):
                old_key, old = self._cache.popitem(last=False)
                self.log("compile_evicted", key=old_key[:16], instance=old.info.name)
            return instance

    # ------------------------------------------------------------------------------------------- requests
    def instance(self, domain_rddl: bytes, instance_rddl: bytes, source: str, field: str,
                 until: float | None, client: str | None = None, niceness: int = 0) -> CompiledInstance:
        """The compiled instance of an RDDL pair (UTF-8 bytes, as the client sent them: only the compiler process
        decodes them), from the cache or compiled now; waits at most until ``until`` (``time.monotonic()``;
        ``None``: as long as the compilation takes). A compilation this call starts is charged to ``client`` and runs
        in a scheduling group at ``niceness``.
        ``RequestError`` names ``field``."""
        key = text_key(domain_rddl, instance_rddl)
        with self._lock:
            if self._closed:
                raise RequestError("the daemon is shutting down", reason="busy")
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            job = self._jobs.get(key)
            if job is None:
                job = self._jobs[key] = _Job(key, (domain_rddl, instance_rddl), source, field)
                job.client, job.niceness = client, niceness
                threading.Thread(target=self._run, args=(job,), daemon=True, name="ippc-compile").start()
            job.waiters += 1
        finished = job.done.wait(None if until is None else max(0.0, until - time.monotonic()))
        with self._lock:
            job.waiters -= 1
            if not finished and job.waiters == 0:
                self._cancel(job, "every request waiting for it gave up")
        if not finished:
            raise RequestError(f"gave up compiling {source}: the client's timeout passed", field, "busy")
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def _cancel(self, job: _Job, why: str, kill: bool = False) -> None:
        """Cancel ``job`` (caller holds the lock), or keep it from starting. A running compilation is interrupted
        (its process stays for the next job; killed if it has not answered within ``CANCEL_GRACE`` s); a compiler
        process still starting finishes starting and waits for the next job; ``kill``: kill the process at once."""
        if job.cancelled is None and not job.done.is_set():
            job.cancelled = why
            compiler = job.compiler
            if compiler is not None and kill:
                compiler.process.kill()
            elif compiler is not None and job.sent:
                compiler.interrupt()
                timer = threading.Timer(CANCEL_GRACE, self._kill_unanswered, (job, compiler))
                timer.daemon = True
                timer.start()
            self._slots.notify_all()

    def _kill_unanswered(self, job: _Job, compiler: _Compiler) -> None:
        if not job.answered:
            self._charge(job, compiler)             # before the kill, while the process's CPU can be read
        with self._lock:
            if not job.answered and compiler.process.is_alive():
                compiler.process.kill()
                self.log("compile_killed", source=job.source, key=job.key[:16], seconds=CANCEL_GRACE,
                         why="a cancelled compilation did not stop")

    def prestart(self) -> None:
        """Start one compiler process now (the daemon does at start), so that the first compilation does not wait
        for the RDDL front end to load."""
        with self._lock:
            if not self._idle and not self._closed:
                self._idle.append(_Compiler(self.compile_function, self.settings.compile_priority))

    def close(self) -> None:
        """Cancel every compilation and stop every compiler process (daemon shutdown); never blocks for long."""
        with self._lock:
            self._closed = True
            for job in list(self._jobs.values()):
                self._cancel(job, "the daemon is shutting down", kill=True)
            idle, self._idle = self._idle, []
        for compiler in idle:
            compiler.kill()

    # ------------------------------------------------------------------------------------------- the work
    def _run(self, job: _Job) -> None:
        start = time.monotonic()
        compiler = self._take_compiler(job)
        try:
            if compiler is not None:
                job.result = self._compile(job, compiler)
        except RequestError as exc:
            job.error = exc
        finally:
            keep = False
            with self._lock:
                if job.cancelled is not None:
                    job.error = RequestError(f"compilation of {job.source} was cancelled: {job.cancelled}",
                                             job.field, "busy")
                    self.log("compile_cancelled", source=job.source, key=job.key[:16], why=job.cancelled,
                             seconds=round(time.monotonic() - start, 3))
                if compiler is not None:
                    self._busy -= 1
                    keep = compiler.stays and compiler.process.is_alive() and not self._closed
                    if keep:
                        self._idle.append(compiler)
                    self._slots.notify_all()
                self._jobs.pop(job.key, None)
            if compiler is not None and not keep:
                compiler.kill()
            job.done.set()

    def _take_compiler(self, job: _Job) -> _Compiler | None:
        """A compiler process for ``job`` once fewer than ``max_compiles`` are busy; None if cancelled first."""
        with self._lock:
            while self._busy >= self.settings.max_compiles and job.cancelled is None:
                self._slots.wait()
            if job.cancelled is not None:
                return None
            self._busy += 1
            compiler = self._idle.pop() if self._idle else None
        if compiler is None:
            compiler = _Compiler(self.compile_function, self.settings.compile_priority)
        with self._lock:
            job.compiler = compiler
        return compiler

    def _compile(self, job: _Job, compiler: _Compiler) -> CompiledInstance | None:
        """Run ``job`` on ``compiler`` (waiting for it to start first); None if cancelled before it was sent.
        ``compiler.stays`` says afterwards whether the process serves another job."""
        settings = self.settings
        if not compiler.ready:
            if not compiler.wait(STARTUP_SECONDS):
                raise RequestError(f"the compiler process did not start within {STARTUP_SECONDS:g} s", job.field,
                                   "internal")
            compiler.ready = compiler.stays = self._receive(job, compiler) == ("ready",)
        with self._lock:
            if job.cancelled is not None:
                return None                 # cancelled while its process started: the process waits for the next
            job.sent, compiler.stays = True, False
            job.cpu_at_start = compiler.cpu_seconds()
        start = time.monotonic()
        compiler.conn.send((*job.texts, job.source, compile_limits(settings), settings.compile_memory_mb,
                            job.niceness))
        self.log("compile_started", source=job.source, key=job.key[:16], pid=compiler.process.pid)
        if not compiler.wait(settings.compile_seconds):
            self._charge(job, compiler)
            compiler.process.kill()
            self.log("compile_killed", source=job.source, key=job.key[:16], seconds=settings.compile_seconds)
            raise RequestError(f"compiling {job.source} took longer than {settings.compile_seconds:g} s "
                               "(compile_seconds); the compilation was stopped", job.field, "limit")
        reply, stays = self._receive(job, compiler)
        with self._lock:
            job.answered, compiler.stays = True, stays
        cpu = self._charge(job, compiler)
        kind, *rest = reply
        if kind == "cancelled":
            raise RequestError(f"compilation of {job.source} was cancelled", job.field, "busy")
        seconds = round(time.monotonic() - start, 3)
        if kind == "ok":
            npz, info = rest
            compiled = self._store(job.key, CompiledInstance(hashlib.sha256(npz).hexdigest(), info, npz))
            with self._lock:
                self.compiles += 1
            self.log("compiled", instance=info.name, key=job.key[:16], states=info.n_states, actions=info.n_actions,
                     bytes=len(npz), seconds=seconds, cpu_seconds=cpu)
            return compiled
        if kind == "bug":
            message, trace = rest
            self.log("compile_failed", source=job.source, key=job.key[:16], message=message, traceback=trace)
            raise RequestError(f"internal error in planner {settings.planner_id} while compiling {job.source}: "
                               f"{message} (a bug of the compiler, not necessarily of the RDDL; the daemon's log has "
                               "the traceback)", job.field, "internal")
        self.log("compile_refused", source=job.source, key=job.key[:16], kind=kind, message=rest[0], seconds=seconds,
                 cpu_seconds=cpu)
        raise RequestError(f"cannot compile the instance: {rest[0]}", job.field, "limit" if kind == "limit" else
                           "request")

    def _charge(self, job: _Job, compiler: _Compiler) -> float:
        """Charge the CPU seconds ``compiler`` spent on ``job`` so far to the job's client, once (the answer and the
        kill of a stubborn process may race); returns them."""
        cpu = round(max(0.0, compiler.cpu_seconds() - job.cpu_at_start), 3)
        with self._lock:
            if job.charged:
                return cpu
            job.charged = True
        if self.charge is not None and job.client is not None:
            self.charge(job.client, cpu)
        return cpu

    def _receive(self, job: _Job, compiler: _Compiler) -> tuple[Any, ...]:
        """The next message of ``compiler``; ``RequestError`` if it died (killed on cancellation, or crashed)."""
        try:
            message: tuple[Any, ...] = compiler.conn.recv()
            return message
        except (EOFError, OSError):
            compiler.process.join(5.0)
            if job.cancelled is not None:
                raise RequestError(f"compilation of {job.source} was cancelled", job.field, "busy") from None
            code = compiler.process.exitcode
            self.log("compiler_died", source=job.source, key=job.key[:16], exit_code=code)
            raise RequestError(f"the compiler process died while compiling {job.source} (exit code {code}; "
                               "killed for memory by the system?)", job.field, "internal") from None
