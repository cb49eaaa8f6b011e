"""Fair-share CPU priority by client (decay-usage scheduling, as in 4.4BSD): the planning of a client that has used
much CPU recently runs at a low priority, so that the decisions of a light client, which wake up now and then for
a millisecond of work, preempt it at once.

The daemon charges every decision's CPU seconds (measured in the worker) to the decision's client (``Usage``); the
charge decays exponentially with ``fair_half_life``. A client's decayed usage divided by the mean lifetime of a
charge (``half_life / ln 2``) is its recent CPU *share*: the number of cores it kept busy lately (a client planning
on one core without pause tends to 1). ``SharePolicy.priority`` maps the share to a ``Priority``: normal below
``fair_light_share``; niceness 5, 10, 15 between; at and above ``fair_heavy_share`` niceness 19, or the
``SCHED_IDLE`` policy (``fair_idle``: the kernel preempts an idle-policy thread whenever a normal one wakes up).

Priorities are lowered only while several clients are active on the daemon (``WorkerPool.contended``): a heavy
client alone plans at normal priority, so that it does not yield to other work on a shared machine either (measured
before this rule, on a machine at load 6: 1.6x slower decisions alone). The worker runs each decision at its
priority (``PriorityThreads``) and lowers it during a long decision as its CPU use grows; an unprivileged process
can lower a thread's priority but never raise it again, so threads are kept per priority and a thread is never moved
back up (a worker's command loop that was lowered during a decision hands its work to a new thread at normal
priority).

Thread priorities order the threads of one scheduling group. Under Linux's autogroup scheduling (each session a group,
where processes are in the root CPU cgroup) the groups share the machine at their group's weight, whatever the
priorities of the threads inside: a worker at ``SCHED_IDLE`` alone in its group would still take a full group's
share from every other group, the daemon's own among them. So each worker is a session of its own
(``server.process.own_scheduling_group``) and sets its group's niceness (``GroupNiceness``, ``/proc/self/autogroup``)
to the niceness of the call it runs (19 for ``SCHED_IDLE``); a process may set any niceness from 0 to 19 on its own
group, up and down, at most once per 0.1 s across the machine (the kernel answers ``EAGAIN`` otherwise: the watchdog
tries again at its next tick).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
DEMOTE_POLL = 0.1       # seconds between the checks of a running decision's CPU use
_PRUNE_AT = 1024        # clients remembered before charges decayed to nothing are forgotten
_NEGLIGIBLE = 1e-3      # CPU seconds


@dataclass(frozen=True, order=True)
class Priority:
    """A thread's scheduling priority, lowest last in the order: ``idle`` (``SCHED_IDLE``), then ``niceness``."""

    idle: bool = False
    niceness: int = 0


NORMAL = Priority()
LOWEST = Priority(True, 19)


@dataclass(frozen=True)
class SharePolicy:
    """The priority of a client's planning from its decayed CPU usage (module docstring). The daemon sends it
    (``wire``) with each decision; the worker uses it to lower a long decision."""

    half_life: float = 10.0
    light_share: float = 0.02
    heavy_share: float = 0.1
    idle: bool = True

    @property
    def wire(self) -> tuple[float, float, float, bool]:
        """The policy as a plain tuple, as the daemon sends it with each decision (``SharePolicy(*wire)``; a tuple
        pickles in a tenth of the time of the dataclass)."""
        return self.half_life, self.light_share, self.heavy_share, self.idle

    def share(self, usage: float) -> float:
        """The recent share of a core of ``usage`` decayed CPU seconds."""
        return usage * math.log(2) / self.half_life

    def priority(self, usage: float) -> Priority:
        """``NORMAL`` below ``light_share``; niceness 5, 10 or 15 in three equal steps up to ``heavy_share``; at and
        above it, niceness 19 with ``SCHED_IDLE`` if ``idle``."""
        share = self.share(usage)
        if share < self.light_share:
            return NORMAL
        if share >= self.heavy_share:
            return Priority(self.idle, 19)
        step = int(3 * (share - self.light_share) / (self.heavy_share - self.light_share))
        return Priority(False, 5 * (1 + min(step, 2)))


class Usage:
    """Decayed CPU seconds by client (thread-safe). ``now`` is ``time.monotonic()`` unless given (tests)."""

    def __init__(self, half_life: float) -> None:
        self.half_life = half_life
        self._charged: dict[str, tuple[float, float]] = {}     # client -> (usage, at)
        self._lock = threading.Lock()

    def _decayed(self, client: str, now: float) -> float:
        usage, at = self._charged.get(client, (0.0, now))
        return usage * 0.5 ** (max(0.0, now - at) / self.half_life)

    def of(self, client: str, now: float | None = None) -> float:
        """``client``'s decayed CPU seconds at ``now``."""
        now = time.monotonic() if now is None else now
        with self._lock:
            return self._decayed(client, now)

    def charge(self, client: str, seconds: float, now: float | None = None) -> float:
        """Add ``seconds`` of CPU to ``client``'s usage; returns the new usage."""
        now = time.monotonic() if now is None else now
        with self._lock:
            usage = self._decayed(client, now) + max(0.0, seconds)
            self._charged[client] = (usage, now)
            if len(self._charged) > _PRUNE_AT:
                self._charged = {c: (self._decayed(c, now), now) for c in self._charged
                                 if self._decayed(c, now) >= _NEGLIGIBLE or c == client}
            return usage

    def __len__(self) -> int:
        return len(self._charged)


def set_thread_priority(tid: int, priority: Priority, base: int = 0) -> None:
    """Give native thread ``tid`` niceness ``base + priority.niceness`` (at most 19) and, if ``priority.idle``, the
    ``SCHED_IDLE`` policy. Only ever lowers a priority (an unprivileged process cannot raise one); where the system
    refuses ``SCHED_IDLE``, the niceness alone stays."""
    niceness = min(19, base + priority.niceness)
    if os.getpriority(os.PRIO_PROCESS, tid) < niceness:
        os.setpriority(os.PRIO_PROCESS, tid, niceness)
    if priority.idle and os.sched_getscheduler(tid) != os.SCHED_IDLE:
        try:
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass


class GroupNiceness:
    """The niceness of this process's autogroup (``path``, ``/proc/self/autogroup``: ``/autogroup-N nice K``);
    ``want`` sets it, at once or, where the kernel refuses for now, at a later ``apply``. Does nothing where the file
    cannot be read (no autogroup support), nor in a process that does not lead its session (``own``, by default
    whether it does: the group is shared with other processes)."""

    def __init__(self, path: str = "/proc/self/autogroup", own: bool | None = None) -> None:
        self.path = Path(path)
        try:
            own = os.getsid(0) == os.getpid() if own is None else own
            self.current: int | None = int(self.path.read_text().split()[-1]) if own else None
        except (OSError, ValueError, IndexError):
            self.current = None
        self.wanted = self.current

    def want(self, niceness: int) -> None:
        self.wanted = niceness
        self.apply()

    def apply(self) -> None:
        """Set the wanted niceness if it is not set yet (no error: refused now, tried again at the next call)."""
        if self.current is None or self.wanted is None or self.wanted == self.current:
            return
        try:
            self.path.write_text(str(self.wanted))
            self.current = self.wanted
        except OSError:                     # EAGAIN: another group's niceness changed within the last 0.1 s
            pass


def group_niceness(priority: Priority) -> int:
    """The niceness of a group whose one busy thread runs at ``priority`` (19 for ``SCHED_IDLE``)."""
    return 19 if priority.idle else min(19, priority.niceness)


class _Lane:
    """One thread running calls at one priority (which only goes down)."""

    def __init__(self, priority: Priority, base: int) -> None:
        self.priority = priority
        self.base = base
        self._calls: list[tuple[Callable[[], Any], Future] | None] = []
        self._ready = threading.Condition()
        started = threading.Event()
        self.tid = 0

        def serve() -> None:
            self.tid = threading.get_native_id()
            set_thread_priority(self.tid, priority, base)
            started.set()
            while True:
                with self._ready:
                    while not self._calls:
                        self._ready.wait()
                    item = self._calls.pop(0)
                if item is None:
                    return
                call, future = item
                if future.set_running_or_notify_cancel():
                    try:
                        future.set_result(call())
                    except BaseException as exc:  # noqa: BLE001 -- the caller re-raises it
                        future.set_exception(exc)

        threading.Thread(target=serve, daemon=True, name=f"ippc-plan-{priority.niceness}"
                         f"{'-idle' if priority.idle else ''}").start()
        started.wait()

    def submit(self, call: Callable[[], Any]) -> Future:
        future: Future = Future()
        with self._ready:
            self._calls.append((call, future))
            self._ready.notify()
        return future

    def close(self) -> None:
        """End the thread once its calls are done."""
        with self._ready:
            self._calls.append(None)
            self._ready.notify()


class PriorityThreads:
    """Runs one call at a time (the worker's decisions and agent builds) at its client's priority: a call at normal
    priority on the calling thread (no hand-over: light clients' decisions pay nothing), any other on a thread kept
    for that priority while the caller waits. A watchdog thread wakes every ``DEMOTE_POLL`` s and lowers the thread
    of a running call as the call's CPU seconds add to its client's usage. All this only while ``contended()``:
    otherwise (one client alone on the daemon) every call runs at normal priority, so that it does not yield to
    other work on the machine either. A caller lowered that way must not serve light clients afterwards: ``lowered``
    tells it so, and ``carry_on`` continues its work on a fresh thread at normal priority (made by the watchdog,
    which stays at normal priority). With ``group`` (a worker that is a scheduling group of its own), the group's
    niceness follows the priority of the running call (module docstring)."""

    def __init__(self, contended: Callable[[], bool] = lambda: True, group: GroupNiceness | None = None) -> None:
        self.base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        self._contended = contended
        self._group = group
        self._lanes: dict[Priority, _Lane] = {}
        self._watch = threading.Condition()
        self._running: tuple[int, SharePolicy, float, float] | None = None   # tid, policy, usage, CPU at start
        self._priority: dict[int, Priority] = {}        # by tid: the threads the watchdog lowered
        self._spawn: list[tuple[Callable[[], None], threading.Event]] = []
        threading.Thread(target=self._watchdog, daemon=True, name="ippc-plan-watchdog").start()

    def run(self, call: Callable[[], T], policy: SharePolicy, usage: float) -> tuple[T, float]:
        """``call()`` at ``policy.priority(usage)``, lowered as it runs; its result and the process's CPU seconds
        meanwhile (the call's: the caller only waits)."""
        priority = policy.priority(usage) if self._contended() else NORMAL
        lane = None if priority == NORMAL else (self._lanes.pop(priority, None) or _Lane(priority, self.base))
        tid = threading.get_native_id() if lane is None else lane.tid
        start = time.process_time()
        with self._watch:                   # the watchdog sees it at its next tick (no wake-up: light calls are short)
            self._running = (tid, policy, usage, start)
            self._priority.setdefault(tid, priority)
            if self._group is not None:
                self._group.want(group_niceness(self._priority[tid]))
        try:
            result: T = call() if lane is None else lane.submit(call).result()
        finally:
            with self._watch:
                self._running = None
            if lane is not None:
                lane.priority = self._priority.pop(tid, lane.priority)
                if self._lanes.setdefault(lane.priority, lane) is not lane:
                    lane.close()                # lowered to a priority that has its thread already
        return result, time.process_time() - start

    def lowered(self) -> bool:
        """Whether the watchdog lowered the calling thread's priority."""
        with self._watch:
            return self._priority.get(threading.get_native_id(), NORMAL) != NORMAL

    def carry_on(self, work: Callable[[], None]) -> None:
        """Run ``work`` on a new non-daemon thread at normal priority; returns once it has started (so that the
        process lives on if the calling thread, the main one, ends next)."""
        started = threading.Event()
        with self._watch:
            self._priority.pop(threading.get_native_id(), None)
            self._spawn.append((work, started))
            self._watch.notify_all()
        started.wait()

    def _watchdog(self) -> None:
        while True:
            with self._watch:
                self._watch.wait(DEMOTE_POLL)
                for work, started in self._spawn:
                    threading.Thread(target=work, name="ippc-worker-loop", daemon=False).start()
                    started.set()
                self._spawn.clear()
                running = self._running
                if running is not None and self._contended():
                    tid, policy, usage, start = running
                    lower = policy.priority(usage + time.process_time() - start)
                    if lower > self._priority.get(tid, NORMAL):
                        with contextlib.suppress(OSError):      # tried again at the next tick
                            set_thread_priority(tid, lower, self.base)
                            self._priority[tid] = lower
                        if self._group is not None:
                            self._group.wanted = group_niceness(lower)
                if self._group is not None:
                    self._group.apply()
