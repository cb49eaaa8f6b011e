"""Child processes that never outlive the daemon."""

from __future__ import annotations

import multiprocessing
import os
import threading


def exit_with_parent() -> None:
    """In a spawn-started child: exit as soon as the parent process is gone, even killed by SIGKILL, even while the
    child's main thread is busy (a planner in a long decision, a compilation): a thread waits on the parent's
    sentinel. No orphan survives the daemon, and multiprocessing's resource tracker, which exits once every process
    holding its pipe has, goes with them."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def own_scheduling_group() -> None:
    """In a worker or compiler process: become a session of its own (``setsid``), which under Linux's autogroup
    scheduling (``/proc/sys/kernel/sched_autogroup_enabled``, used where the process is in the root CPU cgroup) is
    also a scheduling group of its own. Within one group a ``SCHED_IDLE`` thread yields to every other thread of
    the group, but the group as a whole competes with the machine's other groups at normal weight: a heavy client's
    planning left in the daemon's group uses up that group's share of the machine, and the daemon's light threads
    then wait behind other groups' work on a busy machine. Elsewhere (a container's cgroup) this changes nothing
    but the session; signals do not matter: the daemon stops its children itself, and they exit with it."""
    try:
        os.setsid()
    except PermissionError:         # already a session leader
        pass
