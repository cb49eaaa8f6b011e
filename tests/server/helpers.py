"""Processes for the daemon tests: a planner daemon or a Zenoh router as a subprocess on a free loopback port.

Every process is started with ``subprocess`` (never fork after zenoh.open), waited for with a timeout, and
terminated (then killed) in ``stop``; the context managers stop them also when a test fails. A thread reads each
process's stderr (the daemon's JSON log) into its log file and its list of events, so that a test waits for a logged
event on a condition (``wait_for_event``), never by sleeping.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from client.daemon.local import terminate
from planner.mdp import FactoredMDP
from tests.agents.mdps import random_factored_mdp

ROOT = Path(__file__).resolve().parents[2]
READY = "IPPC-PLANNER-READY"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def boolean_mdp(seed: int = 0, n: int = 6, n_actions: int = 4, horizon: int = 12) -> FactoredMDP:
    """A random factored MDP over ``n`` boolean variables (named x0..x{n-1}) with stochastic dynamics."""
    return random_factored_mdp(np.random.default_rng(seed), cardinality=(2,) * n, n_actions=n_actions,
                               horizon=horizon)


class Proc:
    """A subprocess whose stdout is scanned for a ready line; stderr goes to ``log_path``."""

    def __init__(self, args: list[str], log_path: Path, ready: str, timeout: float = 30.0,
                 cwd: Path = ROOT) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 -- closed in stop()
        self._events: list[dict[str, Any]] = []
        self._logged = threading.Condition()
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env)
        self._reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._reader.start()
        self.ready_line = self._wait_for(ready, timeout)

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._logged:
                self._log.write(line)
                self._log.flush()
                if line.startswith("{"):
                    self._events.append(json.loads(line))
                self._logged.notify_all()

    def events(self, event: str) -> list[dict[str, Any]]:
        """The ``event`` lines logged so far."""
        with self._logged:
            return [e for e in self._events if e.get("event") == event]

    def wait_for_event(self, event: str, timeout: float, where: Callable[[dict[str, Any]], bool] = lambda e: True,
                       ) -> dict[str, Any]:
        """The first logged ``event`` satisfying ``where``, waiting up to ``timeout`` s for it (AssertionError)."""
        def found() -> dict[str, Any] | None:
            return next((e for e in self._events if e.get("event") == event and where(e)), None)

        with self._logged:
            if not self._logged.wait_for(lambda: found() is not None, timeout):
                raise AssertionError(f"no {event} event logged within {timeout} s: {self._events[-5:]}")
            match = found()
        assert match is not None
        return match

    def _wait_for(self, marker: str, timeout: float) -> str:
        assert self.proc.stdout is not None
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if ready:
                line = self.proc.stdout.readline()
                if marker in line:
                    return line.strip()
                if not line and self.proc.poll() is not None:
                    break
            elif self.proc.poll() is not None:
                break
        self.stop()
        raise RuntimeError(f"process {self.proc.args} did not get ready: {self.log_path.read_text()[-3000:]}")

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def stop(self, timeout: float = 10.0) -> int | None:
        status = terminate(self.proc, timeout)
        self._reader.join(10.0)
        with self._logged:
            self._log.close()
        return status

    def log_events(self) -> list[dict[str, Any]]:
        """The JSON log lines written so far."""
        with self._logged:
            return list(self._events)

    def __enter__(self) -> Proc:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_daemon(tmp: Path, *args: str, name: str = "daemon", timeout: float = 40.0, cwd: Path = ROOT) -> Proc:
    """``ippc serve ARGS`` as a subprocess (in ``cwd``); returns once it printed its ready line."""
    return Proc([sys.executable, "-m", "client", "serve", *args], tmp / f"{name}.log", READY, timeout, cwd)


def start_router(tmp: Path, endpoint: str, config: str | None = None, cwd: Path = ROOT) -> Proc:
    """``ippc router --listen ENDPOINT [--config FILE]`` as a subprocess (a Python Zenoh session in router mode)."""
    args = [sys.executable, "-m", "client", "router", "--listen", endpoint]
    args += ["--config", config] if config else []
    return Proc(args, tmp / "router.log", "IPPC-ROUTER-READY", 30.0, cwd)


def write_config(path: Path, body: dict[str, Any]) -> Path:
    """Write a JSON config file (JSON is valid JSON5)."""
    path.write_text(json.dumps(body, indent=2))
    return path


def wait_for_planners(endpoint: str, expected: list[str], seconds: float = 30.0, **kwargs: Any) -> list[str]:
    """Poll ``discover_planners`` until it lists exactly ``expected`` (a READY daemon's liveliness token still has to
    travel through a router, which takes a while on a loaded machine); returns the last listing."""
    from client.daemon.session import discover_planners

    deadline = time.monotonic() + seconds
    found = discover_planners(endpoint, **kwargs)
    while found != expected and time.monotonic() < deadline:
        time.sleep(0.2)
        found = discover_planners(endpoint, **kwargs)
    return found


def descendants(pid: int) -> list[int]:
    """The pids of every living descendant of process ``pid`` (children, their children, ...), from /proc."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        children = [child for child, parent in parents.items() if parent in frontier]
        found += children
        frontier = children
    return found


def wait_all_gone(pids: Iterable[int], timeout: float) -> list[int]:
    """Wait (on pidfds: no polling) up to ``timeout`` s for the processes ``pids`` to exit; returns those still
    running."""
    end = time.monotonic() + timeout
    left = []
    for pid in pids:
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        try:
            if not select.select([fd], [], [], max(0.0, end - time.monotonic()))[0]:
                left.append(pid)
        finally:
            os.close(fd)
    return left
