"""Start a planner daemon (``ippc serve``) as a child process on a free loopback port, for demos and scripts.

    with LocalDaemon(["--agent", "vbp", "--lookahead", "4"]) as daemon:
        report = play(mdp, episodes=5, seed=0, endpoint=daemon.endpoint)

The child is a separate interpreter (``python -m client serve``), never a fork of this process, so it is
safe to use after Zenoh sessions were opened here. ``stop`` sends SIGTERM, waits, and kills as a last resort.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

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


class LocalDaemon:
    """``ippc serve ARGS --listen tcp/127.0.0.1:<free port>``; ``endpoint`` and ``planner_id`` once ready.

    The daemon's stderr (its JSON decision log) goes to ``log_path`` (a temporary file unless given).
    """

    def __init__(self, args: Sequence[str] = (), *, timeout: float = 60.0, log_path: str | Path | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        if log_path is None:
            handle, name = tempfile.mkstemp(prefix="ippc-daemon-", suffix=".log")
            os.close(handle)
            log_path = name
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "w")  # noqa: SIM115 -- closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "client", "serve", *args, "--listen", self.endpoint],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True)
        self.planner_id = self._wait_ready(timeout)

    def _wait_ready(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            if select.select([self.proc.stdout], [], [], 0.2)[0]:
                line = self.proc.stdout.readline()
                if line.startswith(READY):
                    return line.split()[1]
        status = self.stop()
        tail = self.log_path.read_text()[-2000:]
        why = f"exited with status {status}" if self.proc.returncode is not None and self.proc.returncode > 0 \
            else f"did not start within {timeout:g} s"
        raise RuntimeError(f"the planner daemon {why}:\n{tail}")

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, wait up to ``timeout`` seconds, then SIGKILL; returns the exit status."""
        status = terminate(self.proc, timeout)
        self._log.close()
        return status

    def __enter__(self) -> LocalDaemon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
