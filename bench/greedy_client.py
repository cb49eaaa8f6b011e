"""Another client's act latency on a shared daemon, idle and while one greedy client does its worst, interleaved.

Usage: ``python bench/greedy_client.py [--block 40] [--repetitions 8] [--victim-agent random]
[--victim-instance NAME] [--attacks flood,plan,compile] [--raw FILE.json]``.

A daemon with two workers (default limits and quotas) is started on loopback. The victim, one client with one session
for the whole run, times act round trips (client wall clock, episodes of the victim instance played back to back) in
blocks of ``--block`` acts that alternate between the two conditions, ``--repetitions`` times: *idle* (the greedy
client does nothing and the daemon's processes are quiet) and *loaded* (the greedy client attacks). Both conditions
see the same machine within seconds of each other, so a VM whose idle tail varies several-fold from run to run (2-9 ms
p99 on the 2-core VM of these notes) varies both alike. In a loaded block the greedy client, a separate process, at
once

* floods the daemon with sessions until its quota refuses them (``client_sessions``), then closes five of them (it
  closes the rest before the next idle block),
* plans with vbp at the ceilings (lookahead = the horizon, ``iterations`` at its ceiling, ``tol`` 0) on the largest
  shipped instance, from four sessions and threads, with a step budget of ``--greedy-step-seconds`` (without one a
  decision runs for ``max_step_seconds``, 10 minutes, and the attack could not pause for the idle blocks; each
  decision keeps a core busy for the whole budget either way),
* sends 400-object RDDL (refused) and RDDL texts just below the payload limit (0.9 MB) in a loop, each with a 1 s
  timeout (compilations started, then cancelled: under fair share, once the greedy client is heavy, its compilations
  run at the lowest priority and may not get to the refusal within the second).

Once started (option ceilings probed and refused, the four planning sessions opened), the greedy client pauses
between loaded blocks: it finishes the requests it has in progress, closes its flood and answers; the bench then waits
until the daemon and its child processes use no CPU (``wait_quiet``) before it times an idle block. ``--warmup S``
starts timing a loaded block S seconds after the attacks are under way. ``--attacks`` runs a subset (to tell which
attack costs what). ``--attacker-niceness N`` runs the greedy client's own process at niceness N: on this one-machine
bench its CPU (building and sending megabytes of RDDL) competes with the victim client's process, which on a real
deployment it would not (a remote client spends its own machine's CPU, not the daemon's).

The greedy client is one program: every request names it the same way (``client_identity("greedy")``), as
``PlannerSession`` does. (A client that invents a new name per session escapes the per-client quotas; see the
threat model in docker/README.md.) Fair share (``server.fairshare``) keeps its usage across the blocks, decayed over
the idle ones (a few seconds, against a 10 s half-life).

Prints, per condition, the median and the 99th percentile of all its acts (the target: loaded within 2x of idle),
split into the daemon's part from reading the act request to having the worker's decision (``decision_seconds``) and
the rest (transport, the daemon's request thread, the client); the ratios with a 90% interval from a bootstrap over
the repetitions (an idle and a loaded block resampled together); per repetition, each block's median and maximum.
The daemon runs under bench/daemon_cpu.py, so the run also prints what does not depend on the machine's load: the CPU
seconds of the daemon's request threads per request kind (``open-rddl``: an open with RDDL texts), of its threads and
of its child processes per condition. ``--stats FILE`` names where those accounts (and the daemon's log, FILE with the
suffix ``.log``) go; ``--raw FILE`` saves every timed act (condition, repetition, start time, round trip, decision).

``--alone STEPS`` measures instead what the greedy client's planning costs itself, alone on the daemon: ``STEPS``
decisions of one vbp session at lookahead = the horizon and ``--alone-iterations`` (a fixed amount of work per
decision), their round trips and the worker's CPU seconds.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

GREEDY_INSTANCE = "crossing_traffic_inst_mdp__10"
IDLE, LOADED = "idle", "loaded"
_TICK = os.sysconf("SC_CLK_TCK")


class Victim:
    """One light client's session, its episodes played back to back on the local simulator."""

    def __init__(self, endpoint: str, agent: str, instance: str) -> None:
        from client.daemon.session import PlannerSession
        from planner.rddl import catalog

        self.mdp = catalog.load(instance)
        self.session = PlannerSession(endpoint=endpoint, instance=instance, agent=agent, timeout=120,
                                      client_name="victim")
        self.episode = -1
        self.t = self.mdp.horizon

    def acts(self, n: int) -> np.ndarray:
        """Seconds ``(n, 3)`` of the next ``n`` act round trips: when each started (``time.monotonic``), the client's
        wall clock, and the part of it the daemon measured from reading the request to having the worker's decision
        (``decision_seconds``). Starting an episode (a reset) is not timed."""
        from planner.simulator import Simulator

        out = np.zeros((n, 3))
        for i in range(n):
            if self.t == self.mdp.horizon:
                self.episode += 1
                self.sim = Simulator(self.mdp, self.episode)
                self.state, self.t = self.sim.reset(), 0
                self.session.start_episode(self.episode)
            at = time.monotonic()
            start = time.perf_counter()
            reply = self.session.act(self.t, self.state, self.mdp.horizon - self.t)
            out[i] = at, time.perf_counter() - start, reply.decision_seconds
            assert "fallback" not in reply.diagnostics, reply.diagnostics
            self.state, _ = self.sim.step(self.state, reply.action_index, self.t)
            self.t += 1
        return out

    def close(self) -> None:
        self.session.close()


def heavy_alone(endpoint: str, steps: int, iterations: int) -> np.ndarray:
    """Seconds ``(steps, 2)`` of ``steps`` decisions of one greedy vbp session alone on the daemon: round trip and
    ``decision_seconds``."""
    from client.daemon.session import PlannerSession
    from planner.rddl import catalog

    mdp = catalog.load(GREEDY_INSTANCE)
    seconds: list[tuple[float, float]] = []
    with PlannerSession(endpoint=endpoint, instance=GREEDY_INSTANCE, agent="vbp", timeout=900,
                        options={"lookahead": mdp.horizon, "iterations": iterations, "tol": 0.0},
                        client_name="greedy") as s:
        s.start_episode(0)
        for t in range(steps):
            start = time.perf_counter()
            reply = s.act(t, mdp.init_state, mdp.horizon - t)
            seconds.append((time.perf_counter() - start, reply.decision_seconds))
    return np.array(seconds)


class Gate:
    """Lets the attack threads run while open; ``close`` waits until none is inside a request."""

    def __init__(self) -> None:
        self._open = False
        self._inside = 0
        self._changed = threading.Condition()

    def run(self, call: Callable[[], Any]) -> Any:
        """Wait until the gate is open, then ``call()`` (counted inside)."""
        with self._changed:
            self._changed.wait_for(lambda: self._open)
            self._inside += 1
        try:
            return call()
        finally:
            with self._changed:
                self._inside -= 1
                self._changed.notify_all()

    def open(self) -> None:
        with self._changed:
            self._open = True
            self._changed.notify_all()

    def close(self) -> None:
        with self._changed:
            self._open = False
            self._changed.wait_for(lambda: self._inside == 0)


def greedy(endpoint: str, attacks: set[str], step_seconds: float) -> None:
    """The greedy client (run as its own process), driven by its stdin: ``on`` starts the attacks (answers ``ON``
    once every one is under way), ``off`` pauses them (answers ``OFF`` once no request of this client is in
    progress); it exits at the end of its input. Prints ``GREEDY-READY`` first."""
    import zenoh

    from client.daemon.session import PlannerError, PlannerSession, client_config, client_identity, discover_planners
    from planner.rddl import catalog
    from server import protocol as P
    from tests.server.rddl_texts import SYSADMIN_DOMAIN, sysadmin_instance

    planner = discover_planners(endpoint, timeout=10)[0]
    zs = zenoh.open(client_config(endpoint, 10.0))
    me = client_identity("greedy")

    def send(request: P.Request) -> P.Reply:
        replies = list(zs.get(f"ippc/planner/{planner}/rpc", timeout=60, payload=P.encode(request)))
        return P.decode_reply(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else P.ErrorReply("?")

    for options in ({"lookahead": 10_000}, {"iterations": 10**9}):
        assert isinstance(send(P.OpenRequest(instance=GREEDY_INSTANCE, agent="vbp", options=options, client=me)),
                          P.ErrorReply)
    mdp = catalog.load(GREEDY_INSTANCE)
    gate = Gate()
    planners = [PlannerSession(endpoint=endpoint, instance=GREEDY_INSTANCE, agent="vbp", timeout=900,
                               options={"lookahead": mdp.horizon, "iterations": 10_000, "tol": 0.0},
                               step_seconds=step_seconds, client_name="greedy")
                for _ in range(4 if "plan" in attacks else 0)]

    def plan_forever(s: PlannerSession) -> None:
        t = 0
        try:
            while True:
                step = t % mdp.horizon
                if step == 0:
                    gate.run(functools.partial(s.start_episode, t))
                gate.run(functools.partial(s.act, step, mdp.init_state, mdp.horizon - step))
                t += 1
        except PlannerError as exc:
            print(f"GREEDY-PLANNER-FAILED {exc}", file=sys.stderr, flush=True)

    def compile_forever() -> None:
        slow = sysadmin_instance(50, 45_000)          # 0.9 MB, below the default max_payload_bytes (1 MiB)
        k = 0
        while True:
            gate.run(lambda: send(P.OpenRequest(domain_rddl=SYSADMIN_DOMAIN.encode(), timeout=1.0,
                                                instance_rddl=sysadmin_instance(400).encode(), client=me)))
            gate.run(functools.partial(send, P.OpenRequest(domain_rddl=SYSADMIN_DOMAIN.encode(), timeout=1.0,
                                                           instance_rddl=(slow + f"// {k}\n").encode(), client=me)))
            k += 1

    threads = [threading.Thread(target=plan_forever, args=(s,), daemon=True) for s in planners]
    if "compile" in attacks:
        threads.append(threading.Thread(target=compile_forever, daemon=True))
    for thread in threads:
        thread.start()
    print("GREEDY-READY", flush=True)
    flood: list[P.OpenedReply] = []
    for command in sys.stdin:
        if command.strip() == "on":
            reply: P.Reply = P.ErrorReply("no flood")
            while "flood" in attacks and isinstance(reply := send(P.OpenRequest(
                    instance=GREEDY_INSTANCE, agent="noop", client=me)), P.OpenedReply):
                flood.append(reply)
            for opened in flood[-5:]:                # room for the compilations' opens
                send(P.CloseRequest(opened.session, opened.token))
            del flood[-5:]
            gate.open()
            refusal = reply.message if isinstance(reply, P.ErrorReply) else ""
            print(f"ON {sorted(attacks)}: flood of {len(flood) + 5} sessions before the quota refused more "
                  f"({refusal})", flush=True)
        elif command.strip() == "off":
            gate.close()
            for opened in flood:
                send(P.CloseRequest(opened.session, opened.token))
            flood.clear()
            print("OFF", flush=True)
    os._exit(0)                             # the planning threads wait at the gate: do not close their sessions


def tree_cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system) so far of process ``pid`` and its descendants (``/proc``)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            stat = Path(f"/proc/{p}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            total += (int(fields[11]) + int(fields[12])) / _TICK
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return total


def wait_quiet(pid: int, window: float = 0.3, busy: float = 0.03, timeout: float = 60.0) -> float:
    """Wait until process ``pid`` and its descendants used at most ``busy`` CPU seconds over ``window`` seconds;
    returns the seconds waited (``timeout`` if they never did)."""
    start = time.monotonic()
    before = tree_cpu_seconds(pid)
    while time.monotonic() - start < timeout:
        time.sleep(window)
        now = tree_cpu_seconds(pid)
        if now - before <= busy:
            break
        before = now
    return time.monotonic() - start


class AccountedDaemon:
    """``ippc serve ARGS`` on a free loopback port, run by bench/daemon_cpu.py (CPU accounting in ``stats``, which
    is started afresh: a stale file of an earlier run is removed first)."""

    def __init__(self, args: list[str], stats: Path, timeout: float = 120.0) -> None:
        from client.daemon.local import free_loopback_port
        from server.daemon import READY

        for stale in (stats, Path(f"{stats}.want"), Path(f"{stats}.tmp")):
            stale.unlink(missing_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.stats = stats
        self.log = open(stats.with_suffix(".log"), "w")  # noqa: SIM115 -- closed in stop()
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "bench" / "daemon_cpu.py"), str(stats), "serve",
                                      *args, "--listen", self.endpoint], stdout=subprocess.PIPE, stderr=self.log,
                                     text=True, cwd=ROOT)
        assert self.proc.stdout is not None
        end = time.monotonic() + timeout
        while not (line := self.proc.stdout.readline()).startswith(READY):
            if not line or time.monotonic() > end:
                raise RuntimeError(f"the daemon did not start; see {self.log.name}")
        self.seq = 0

    def snapshot(self) -> dict:
        """The daemon's CPU accounts now (a snapshot taken after this call)."""
        from daemon_cpu import snapshot

        snap = snapshot(self.stats, self.seq)
        self.seq = snap["seq"]
        return snap

    def stop(self) -> None:
        from client.daemon.local import terminate

        terminate(self.proc, 15.0)
        self.log.close()


def summary(name: str, seconds: np.ndarray) -> None:
    """Prints median, p99 and max of the round trips ``seconds[:, 1]`` and of the daemon's part ``seconds[:, 2]``
    (in the worker) and the rest (``[:, 1] - [:, 2]``: transport, the daemon's request thread, the client)."""
    parts = (("round trip", seconds[:, 1]), ("in the worker", seconds[:, 2]), ("rest", seconds[:, 1] - seconds[:, 2]))
    for i, (part, values) in enumerate(parts):
        print(f"{name if i == 0 else '':>26}: {part:>13} median {1000 * np.median(values):8.2f} ms  p99 "
              f"{1000 * np.percentile(values, 99):8.2f} ms  max {1000 * values.max():8.2f} ms"
              + (f"  ({len(values)} acts)" if i == 0 else ""), flush=True)


def ratios(idle: list[np.ndarray], loaded: list[np.ndarray]) -> tuple[float, float]:
    """Loaded over idle median and p99 of the round trips of the blocks pooled."""
    a, b = np.concatenate(idle)[:, 1], np.concatenate(loaded)[:, 1]
    return float(np.median(b) / np.median(a)), float(np.percentile(b, 99) / np.percentile(a, 99))


def bootstrap(idle: list[np.ndarray], loaded: list[np.ndarray], n: int = 2000, seed: int = 0) -> np.ndarray:
    """``(n, 2)`` median and p99 ratios of ``n`` resamples of the repetitions (each an idle and a loaded block)."""
    rng = np.random.default_rng(seed)
    reps = len(idle)
    out = np.zeros((n, 2))
    for k in range(n):
        pick = rng.integers(0, reps, reps)
        out[k] = ratios([idle[i] for i in pick], [loaded[i] for i in pick])
    return out


def cpu_summary(name: str, used: dict) -> None:
    """The daemon's CPU during one condition: per request kind (ms per request) and its busiest threads."""
    kinds = ", ".join(f"{kind} {n} x {1000 * used['cpu'].get(kind, 0.0) / n:.2f} ms"
                      for kind, n in sorted(used["count"].items()))
    threads = sorted(used["threads"].items(), key=lambda item: -item[1])[:6]
    print(f"{name:>26}: daemon process {used['process']:.2f} CPU s; request/compile threads: {kinds}", flush=True)
    print(f"{'':>26}  busiest threads (CPU s): " + ", ".join(f"{t} {s:.2f}" for t, s in threads), flush=True)
    print(f"{'':>26}  its child processes (CPU s): " + ", ".join(f"{c} {s:.2f}" for c, s in
                                                              sorted(used["children"].items())), flush=True)


def add(total: dict, used: dict) -> dict:
    """The sum of two ``daemon_cpu.difference`` accounts."""
    out: dict = {"process": total.get("process", 0.0) + used["process"]}
    for key in ("cpu", "count", "threads", "children"):
        mine = total.get(key, {})
        out[key] = {k: mine.get(k, 0) + used[key].get(k, 0) for k in {*mine, *used[key]}}
    return out


def alone(args: argparse.Namespace) -> None:
    """``--alone``: the greedy client's planning alone on the daemon."""
    from daemon_cpu import difference

    daemon = AccountedDaemon(["--workers", "2", "--agent", "noop", "--planner-id", "bench"], args.stats.resolve())
    try:
        heavy_alone(daemon.endpoint, 2, args.alone_iterations)                          # warm up
        before = daemon.snapshot()
        seconds = heavy_alone(daemon.endpoint, args.alone, args.alone_iterations)
        used = difference(daemon.snapshot(), before)
    finally:
        daemon.stop()
    print(f"load average {os.getloadavg()}", flush=True)
    print(f"greedy alone, {args.alone_iterations} iterations: round trip median {1000 * np.median(seconds[:, 0]):.2f}"
          f" ms, max {1000 * seconds[:, 0].max():.2f} ms; in the worker median {1000 * np.median(seconds[:, 1]):.2f} "
          "ms", flush=True)
    cpu_summary("daemon", used)


def interleaved(args: argparse.Namespace) -> None:
    """The victim's blocks, idle and loaded in turn (module docstring)."""
    from daemon_cpu import difference

    daemon = AccountedDaemon(["--workers", "2", "--agent", "noop", "--planner-id", "bench"], args.stats.resolve())
    blocks: dict[str, list[np.ndarray]] = {IDLE: [], LOADED: []}
    used: dict[str, dict] = {IDLE: {}, LOADED: {}}
    victim_cpu = {IDLE: 0.0, LOADED: 0.0}
    waited: list[float] = []
    try:
        victim = Victim(daemon.endpoint, args.victim_agent, args.victim_instance)
        victim.acts(20)                                                                  # warm up
        attacker = subprocess.Popen([sys.executable, __file__, "--greedy", daemon.endpoint, "--attacks",
                                     args.attacks, "--greedy-step-seconds", str(args.greedy_step_seconds)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                    preexec_fn=lambda: os.nice(args.attacker_niceness))
        assert attacker.stdin is not None and attacker.stdout is not None

        def tell(command: str, answer: str) -> str:
            assert attacker.stdin is not None and attacker.stdout is not None
            attacker.stdin.write(command + "\n")
            attacker.stdin.flush()
            line = attacker.stdout.readline()
            assert line.startswith(answer), line
            return line.strip()

        try:
            line = attacker.stdout.readline()
            assert line.startswith("GREEDY-READY"), line
            for rep in range(args.repetitions):
                for condition in (IDLE, LOADED):
                    if condition == IDLE:
                        tell("off", "OFF")
                        waited.append(wait_quiet(daemon.proc.pid))
                    else:
                        started = tell("on", "ON")
                        if rep == 0:
                            print(f"greedy client: {started}", flush=True)
                        time.sleep(args.warmup)
                    before = daemon.snapshot()
                    cpu = time.process_time()
                    blocks[condition].append(victim.acts(args.block))
                    victim_cpu[condition] += time.process_time() - cpu
                    used[condition] = add(used[condition], difference(daemon.snapshot(), before))
                print(f"repetition {rep + 1}/{args.repetitions}: " + "; ".join(
                    f"{c} median {1000 * np.median(blocks[c][-1][:, 1]):.2f} max "
                    f"{1000 * blocks[c][-1][:, 1].max():.2f} ms" for c in (IDLE, LOADED)), flush=True)
        finally:
            attacker.stdin.close()
            attacker.wait(60)
            rusage = resource.getrusage(resource.RUSAGE_CHILDREN)    # the attacker is the first child waited for
            victim.close()
    finally:
        daemon.stop()
    print(f"load average {os.getloadavg()}; the greedy client process used {rusage.ru_utime + rusage.ru_stime:.1f} "
          f"CPU s; waited {min(waited):.1f}-{max(waited):.1f} s for a quiet daemon before the idle blocks", flush=True)
    summary("idle daemon", np.concatenate(blocks[IDLE]))
    summary("under the greedy client", np.concatenate(blocks[LOADED]))
    median, p99 = ratios(blocks[IDLE], blocks[LOADED])
    low, high = np.percentile(bootstrap(blocks[IDLE], blocks[LOADED]), [5, 95], axis=0)
    print(f"{'ratio':>26}: median {median:5.2f}x (90% {low[0]:.2f}-{high[0]:.2f})   p99 {p99:5.2f}x "
          f"(90% {low[1]:.2f}-{high[1]:.2f}; bootstrap over the {args.repetitions} repetitions)", flush=True)
    for condition in (IDLE, LOADED):
        medians = [1000 * np.median(b[:, 1]) for b in blocks[condition]]
        print(f"{condition + ' blocks':>26}: medians {min(medians):.2f}-{max(medians):.2f} ms, maxima "
              f"{min(1000 * b[:, 1].max() for b in blocks[condition]):.2f}-"
              f"{max(1000 * b[:, 1].max() for b in blocks[condition]):.2f} ms; victim client CPU "
              f"{victim_cpu[condition]:.2f} s", flush=True)
    cpu_summary("daemon, idle blocks", used[IDLE])
    cpu_summary("daemon, loaded blocks", used[LOADED])
    if args.raw:
        args.raw.write_text(json.dumps({c: [b.tolist() for b in blocks[c]] for c in (IDLE, LOADED)}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--block", type=int, default=40, help="victim acts per block")
    parser.add_argument("--repetitions", type=int, default=8, help="pairs of blocks (idle, then loaded)")
    parser.add_argument("--victim-agent", default="random")
    parser.add_argument("--victim-instance", default="sysadmin_inst_mdp__1")
    parser.add_argument("--attacks", default="flood,plan,compile", help="comma-separated subset of flood,plan,compile")
    parser.add_argument("--attacker-niceness", type=int, default=0,
                        help="niceness of the greedy client's own process (it stands for a remote machine)")
    parser.add_argument("--greedy-step-seconds", type=float, default=2.0,
                        help="the step budget of the greedy client's planning sessions")
    parser.add_argument("--warmup", type=float, default=0.0,
                        help="seconds between the start of the attacks and each timed loaded block")
    parser.add_argument("--alone", type=int, default=0, metavar="STEPS",
                        help="time STEPS decisions of the greedy client's planning alone instead")
    parser.add_argument("--alone-iterations", type=int, default=20)
    parser.add_argument("--stats", type=Path, default=Path("greedy_client_daemon.json"),
                        help="where the daemon's CPU accounts go (and its log, with the suffix .log)")
    parser.add_argument("--raw", type=Path, help="save every timed act here (JSON)")
    parser.add_argument("--greedy", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.greedy:
        greedy(args.greedy, set(args.attacks.split(",")), args.greedy_step_seconds)
        return
    print(f"load average {os.getloadavg()}, {os.cpu_count()} CPUs; victim {args.victim_agent} on "
          f"{args.victim_instance}; greedy vbp at the ceilings on {GREEDY_INSTANCE} ({args.greedy_step_seconds:g} s "
          f"per decision); greedy client process at niceness {args.attacker_niceness}; {args.repetitions} x "
          f"({args.block} idle + {args.block} loaded) acts", flush=True)
    if args.alone:
        alone(args)
    else:
        interleaved(args)


if __name__ == "__main__":
    main()
