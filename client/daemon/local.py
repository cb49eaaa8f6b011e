"""Start a planner daemon (``ippc serve``) as a child process on a free loopback port, for evaluations, demos,
benchmarks and tests.

    with LocalDaemon(["--agent", "vbp", "--lookahead", "4"]) as daemon:
        report = play(mdp, episodes=5, seed=0, endpoint=daemon.endpoint)

The child is a separate interpreter (``python -m client serve``), never a fork of this process, so it is safe to use
after Zenoh sessions were opened here. On Linux the kernel sends it SIGTERM when this process dies, so a killed
evaluation leaves no daemon behind. ``stop`` sends SIGTERM, waits, and kills as a last resort.
"""

from __future__ import annotations

import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from client.daemon.session import PlannerUnavailable
from server.daemon import READY


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def terminate(proc: subprocess.Popen, timeout: float) -> int | None:
    """SIGTERM ``proc``, wait up to ``timeout`` seconds, then SIGKILL; close its stdout; return the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    if proc.stdout is not None:
        proc.stdout.close()
    return proc.returncode


def _die_with_parent() -> None:
    """``preexec_fn`` (Linux): ask the kernel to send SIGTERM to the child when its parent dies."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class LocalDaemon:
    """``ippc serve ARGS --listen tcp/127.0.0.1:<free port>``, started at once; ``endpoint`` and ``planner_id`` once
    it printed its ready line (``PlannerUnavailable`` with the tail of its log if it exits or does not get ready
    within ``timeout`` seconds). A context manager: leaving it stops the daemon.

    The daemon's stderr (its JSON decision log, unless ``--log-file`` is among ``args``) goes to ``log_path``; without
    one, to a temporary file that ``stop`` removes.
    """

    def __init__(self, args: Sequence[str] = (), *, timeout: float = 60.0, log_path: str | Path | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if log_path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="ippc-daemon-")
            log_path = Path(self._tmp.name) / "daemon.log"
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "w")  # noqa: SIM115 -- closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "client", "serve", *args, "--listen", self.endpoint],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True,
                                     preexec_fn=_die_with_parent if sys.platform == "linux" else None)
        self.planner_id = self._wait_ready(timeout)

    def _wait_ready(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            if select.select([self.proc.stdout], [], [], 0.2)[0]:
                line = self.proc.stdout.readline()
                if line.startswith(READY):
                    return line.split()[1]
        self._log.flush()
        tail = self.log_path.read_text()[-2000:] or "no output"
        status = self.stop()
        why = f"exited with status {status}" if status is not None and status > 0 \
            else f"did not start within {timeout:g} s"
        raise PlannerUnavailable(f"the planner daemon {why}:\n{tail}")

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, wait up to ``timeout`` seconds, then SIGKILL; returns the exit status. Idempotent."""
        status = terminate(self.proc, timeout)
        self._log.close()
        if self._tmp is not None:
            self._tmp.cleanup()
        return status

    def __enter__(self) -> LocalDaemon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
