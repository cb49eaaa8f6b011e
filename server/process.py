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
