"""Where a planner daemon spends its CPU, per request kind and per thread (a bench tool, not used by the daemon).

``python bench/daemon_cpu.py STATS.json serve ARGS...`` runs ``ippc serve ARGS`` in this process with accounting:

* every request answered by a request thread (``server.daemon._answer``) adds its thread CPU seconds
  (``time.thread_time``) and its count to its kind: the request's ``type`` (``open`` with RDDL texts is
  ``open-rddl``), read from the payload after the request was answered; where opens are served on threads of their
  own (``server.daemon._serve_open``), that part counts as ``open-served``;
* every compilation thread (``CompileService._run``) adds its thread CPU seconds to ``compile-thread``;
* the CPU seconds of every OS thread of the process (``/proc/self/task/*/stat``; Python threads by their name,
  zenoh's runtime threads by their OS name), of the whole process, and of its child processes: the live ones by
  name (``ippc-compiler``, ``ippc-worker-N``) and the ones that ended (``reaped``, such as killed compilers).

The totals so far are written (atomically) to STATS.json with an increasing ``seq`` when asked for: ``snapshot(path,
seq)`` asks (it creates STATS.json.want, which the daemon looks for every ``PERIOD`` seconds) and waits for a
snapshot newer than ``seq``. CPU seconds do not depend on what else the machine
runs, unlike wall-clock latencies.
"""

from __future__ import annotations

import json
import os
import re
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 0.25
_TYPE = re.compile(rb'"type"\s*:\s*"(\w+)"')
_RDDL = re.compile(rb'"domain_(text"\s*:\s*"|size"\s*:\s*\d)')     # RDDL as JSON strings, or after the JSON object
_TICK = os.sysconf("SC_CLK_TCK")


class Accounts:
    """CPU seconds and counts by kind (thread-safe)."""

    def __init__(self) -> None:
        self.cpu: defaultdict[str, float] = defaultdict(float)
        self.count: defaultdict[str, int] = defaultdict(int)
        self.lock = threading.Lock()

    def add(self, kind: str, seconds: float) -> None:
        with self.lock:
            self.cpu[kind] += seconds
            self.count[kind] += 1


def request_kind(payload: bytes) -> str:
    """``open-rddl``, ``open``, ``act``, ... of a request payload (``?`` if it names no type)."""
    match = _TYPE.search(payload[:4096])
    kind = match.group(1).decode() if match else "?"
    return "open-rddl" if kind == "open" and _RDDL.search(payload) else kind


def thread_seconds() -> dict[str, float]:
    """CPU seconds (user + system) of each OS thread of this process, by name (Python threads by their
    ``threading`` name; same names summed)."""
    python_names = {t.native_id: t.name for t in threading.enumerate()}
    out: defaultdict[str, float] = defaultdict(float)
    for task in Path("/proc/self/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        name = python_names.get(int(task.name), comm)
        out[re.sub(r"-\d+$", "-N", name)] += _ticks(stat)
    return dict(out)


def _ticks(stat: str) -> float:
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def child_seconds() -> dict[str, float]:
    """CPU seconds of the live child processes by name (``/proc``), and of all that ended and were reaped so far
    (``reaped``: their whole lives)."""
    import multiprocessing

    out: defaultdict[str, float] = defaultdict(float)
    for child in multiprocessing.active_children():
        try:
            out[re.sub(r"-\d+$", "-N", child.name)] += _ticks(Path(f"/proc/{child.pid}/stat").read_text())
        except (OSError, ValueError):
            pass
    times = os.times()
    out["reaped"] = times.children_user + times.children_system
    return dict(out)


def install(stats_path: str) -> None:
    """Wrap the daemon's request and compile entry points and start the writer thread."""
    from server import compiler, daemon

    accounts = Accounts()
    answer, run = daemon._answer, compiler.CompileService._run

    def accounted_answer(query: Any, core: Any, *opens: Any) -> None:
        start = time.thread_time()
        payload = b"" if query.payload is None else query.payload.to_bytes()
        answer(query, core, *opens)
        accounts.add(request_kind(payload), time.thread_time() - start)

    def accounted_run(self: Any, job: Any) -> None:
        start = time.thread_time()
        try:
            run(self, job)
        finally:
            accounts.add("compile-thread", time.thread_time() - start)

    daemon._answer = accounted_answer  # type: ignore[assignment]
    compiler.CompileService._run = accounted_run  # type: ignore[method-assign]
    if hasattr(daemon, "_serve_open"):            # opens served on threads of their own (after their decoding)
        serve_open = daemon._serve_open

        def accounted_open(query: Any, core: Any, request: Any) -> None:
            start = time.thread_time()
            serve_open(query, core, request)
            accounts.add("open-served", time.thread_time() - start)

        daemon._serve_open = accounted_open

    want = Path(stats_path + ".want")

    def write() -> None:
        seq = 0
        while True:
            time.sleep(PERIOD)
            if not want.exists():
                continue
            seq += 1
            with accounts.lock:
                snapshot = {"seq": seq, "cpu": dict(accounts.cpu), "count": dict(accounts.count),
                            "threads": thread_seconds(), "process": time.process_time(),
                            "children": child_seconds()}
            tmp = stats_path + ".tmp"
            Path(tmp).write_text(json.dumps(snapshot))
            os.replace(tmp, stats_path)
            want.unlink()

    threading.Thread(target=write, daemon=True, name="bench-accounts").start()


def snapshot(path: Path, seq: int, timeout: float = 30.0) -> dict[str, Any]:
    """Ask the daemon for a snapshot and return it (the first in ``path`` with ``seq`` above ``seq``)."""
    Path(f"{path}.want").touch()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            snapshot: dict[str, Any] = json.loads(path.read_text())
            if snapshot["seq"] > seq:
                return snapshot
        except (OSError, ValueError):
            pass
        time.sleep(PERIOD / 2)
    raise TimeoutError(f"no new accounting snapshot in {path}")


def difference(after: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
    """What happened between two snapshots: CPU seconds and counts by kind, by thread, and of the process."""
    def sub(key: str) -> dict[str, float]:
        return {k: v - before[key].get(k, 0) for k, v in after[key].items() if v - before[key].get(k, 0) > 0}
    return {"cpu": sub("cpu"), "count": sub("count"), "threads": sub("threads"), "children": sub("children"),
            "process": after["process"] - before["process"]}


def main() -> None:
    stats_path, *argv = sys.argv[1:]
    sys.path.insert(0, str(ROOT))
    install(stats_path)
    from client.commands.cli import main as cli_main

    sys.exit(cli_main(argv))


if __name__ == "__main__":
    main()
