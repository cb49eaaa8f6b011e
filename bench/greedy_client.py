"""Another client's act latency on a shared daemon, idle and while one greedy client does its worst.

Usage: ``python bench/greedy_client.py [--steps 200] [--victim-agent random] [--victim-instance NAME]
[--attacks flood,plan,compile]``.

A daemon with two workers (default limits and quotas) is started on loopback. The victim, one client with one session,
times ``--steps`` act round trips (client wall clock, episodes of the victim instance played back to back) twice:
on the idle daemon, then while a greedy client, a separate process, at once

* floods the daemon with sessions until its quota refuses them (``client_sessions``), then closes five of them,
* asks for options above the ceilings (refused) and then plans with vbp at the ceilings (lookahead = the horizon,
  ``iterations`` at its ceiling, no deadline) on the largest shipped instance, from four sessions and threads,
* sends 400-object RDDL (refused) and RDDL texts just below the payload limit (0.9 MB) with a 1 s timeout in a loop
  (compilations started, then cancelled), the RDDL in the cheapest form the daemon accepts (after the JSON object;
  as JSON strings for daemons before that form).

``--attacks`` runs a subset (to tell which attack costs what). ``--warmup S`` starts timing the loaded phase S
seconds after every attack is under way: the daemon's fair share (``server.fairshare``) lowers a client's priority
as its recent CPU use grows, so the first seconds of a new greedy client differ from a greedy client that has been
at it for a while. ``--alone STEPS`` measures instead what the greedy client's planning costs itself, alone on the
daemon: ``STEPS`` decisions of one vbp session at lookahead = the horizon and ``--alone-iterations`` (a fixed amount
of work per decision), their round trips and the worker's CPU seconds (with fair share, after its first decisions
they run at the lowest priority: alone, that should cost nothing). ``--attacker-niceness N`` runs the greedy client's
own process at niceness N: on this one-machine bench its CPU (building and sending megabytes of RDDL) competes with the
victim client's process, which on a real deployment it would not (a remote client spends its own machine's CPU, not
the daemon's); the CPU seconds the greedy process used are printed either way.

The greedy client is one program: every request names it the same way (``client_identity("greedy")``), as
``PlannerSession`` does. (A client that invents a new name per session escapes the per-client quotas; see the
threat model in docker/README.md.)

Prints the median and the 99th percentile of both phases and their ratios (the target: within 2x), with the
machine's load average: the machine may be shared, so compare the ratios of one run. Each round trip is split into
the daemon's part from reading the act request to having the worker's decision (``decision_seconds``) and the rest
(transport, the daemon's request thread, the client). The daemon runs under bench/daemon_cpu.py, so the run also
prints what does not depend on the machine's load: the CPU seconds of the daemon's request threads per request kind
(``open-rddl``: an open with RDDL texts), of its threads and of its child processes (``reaped``: the ones that
ended, such as killed compiler processes) in each phase. ``--stats FILE`` names where those accounts (and the
daemon's log, FILE with the suffix ``.log``) go.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

GREEDY_INSTANCE = "crossing_traffic_inst_mdp__10"


def victim_latencies(endpoint: str, agent: str, instance: str, steps: int) -> np.ndarray:
    """Seconds ``(steps, 2)`` of ``steps`` act round trips of one session (episodes played back to back on the local
    simulator): the client's wall clock, and the part of it the daemon measured from reading the request to having
    the worker's decision (``decision_seconds``)."""
    from client.daemon.session import PlannerSession
    from planner.rddl import catalog
    from planner.simulator import Simulator

    mdp = catalog.load(instance)
    seconds: list[tuple[float, float]] = []
    with PlannerSession(endpoint=endpoint, instance=instance, agent=agent, timeout=120, client_name="victim") as s:
        episode = 0
        while len(seconds) < steps:
            sim = Simulator(mdp, episode)
            state = sim.reset()
            s.start_episode(episode)
            for t in range(mdp.horizon):
                start = time.perf_counter()
                reply = s.act(t, state, mdp.horizon - t)
                seconds.append((time.perf_counter() - start, reply.decision_seconds))
                assert "fallback" not in reply.diagnostics, reply.diagnostics
                state, _ = sim.step(state, reply.action_index, t)
                if len(seconds) == steps:
                    break
            episode += 1
    return np.array(seconds)


def heavy_alone(endpoint: str, steps: int, iterations: int) -> np.ndarray:
    """Seconds ``(steps, 2)`` of ``steps`` decisions of one greedy vbp session alone on the daemon (as
    ``victim_latencies``)."""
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


def greedy(endpoint: str, attacks: set[str]) -> None:
    """The greedy client (run as its own process): prints ``GREEDY-RUNNING`` once every attack is under way."""
    import dataclasses
    import json

    import zenoh

    from client.daemon.session import (
        PlannerError,
        PlannerSession,
        PlannerUnavailable,
        client_config,
        client_identity,
        discover_planners,
    )
    from planner.rddl import catalog
    from server import protocol as P
    from tests.server.rddl_texts import SYSADMIN_DOMAIN, sysadmin_instance

    planner = discover_planners(endpoint, timeout=10)[0]
    zs = zenoh.open(client_config(endpoint, 10.0))

    def send(payload: bytes | None = None, **body: object) -> P.Reply:
        replies = list(zs.get(f"ippc/planner/{planner}/rpc", timeout=60,
                              payload=payload or json.dumps({"schema": P.SCHEMA, **body})))
        return P.decode_reply(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else P.ErrorReply("?")

    def send_rddl(domain: str, instance: str, timeout: float | None = None) -> P.Reply:
        """An open with RDDL texts, in the cheapest form for the client that the daemon accepts (the texts after
        the JSON object; as JSON strings for the daemons before that form, to measure them too)."""
        if "domain_rddl" not in {f.name for f in dataclasses.fields(P.OpenRequest)}:
            return send(type="open", domain_text=domain, instance_text=instance, client=me, timeout=timeout)
        return send(P.encode(P.OpenRequest(domain_rddl=domain.encode(), instance_rddl=instance.encode(),
                                           client=me, timeout=timeout)))

    me = client_identity("greedy")
    flood: list[P.OpenedReply] = []
    reply: P.Reply = P.ErrorReply("no flood")
    while "flood" in attacks and isinstance(reply := send(type="open", instance=GREEDY_INSTANCE, agent="noop",
                                                          client=me), P.OpenedReply):
        flood.append(reply)
    for opened in flood[-5:]:                # room for the four planning sessions and one compilation
        send(type="close", session=opened.session, token=opened.token)
    for options in ({"lookahead": 10_000}, {"iterations": 10**9}):
        assert isinstance(send(type="open", instance=GREEDY_INSTANCE, agent="vbp", options=options, client=me),
                          P.ErrorReply)
    mdp = catalog.load(GREEDY_INSTANCE)
    stop = threading.Event()

    def plan_forever() -> None:
        try:
            with PlannerSession(endpoint=endpoint, instance=GREEDY_INSTANCE, agent="vbp", timeout=900,
                                options={"lookahead": mdp.horizon, "iterations": 10_000, "tol": 0.0},
                                client_name="greedy") as s:
                s.start_episode(0)
                t = 0
                while not stop.is_set():
                    s.act(t % mdp.horizon, mdp.init_state, mdp.horizon - t % mdp.horizon)
                    t += 1
                    if t % mdp.horizon == 0:
                        s.start_episode(t)
        except (PlannerError, PlannerUnavailable):
            pass

    def compile_forever() -> None:
        slow = sysadmin_instance(50, 45_000)          # 0.9 MB, below the default max_payload_bytes (1 MiB)
        k = 0
        while not stop.is_set():
            send_rddl(SYSADMIN_DOMAIN, sysadmin_instance(400))
            send_rddl(SYSADMIN_DOMAIN, slow + f"// {k}\n", timeout=1.0)
            k += 1

    threads = [threading.Thread(target=plan_forever, daemon=True) for _ in range(4 if "plan" in attacks else 0)]
    if "compile" in attacks:
        threads.append(threading.Thread(target=compile_forever, daemon=True))
    for thread in threads:
        thread.start()
    refusal = reply.message if isinstance(reply, P.ErrorReply) else ""
    print(f"GREEDY-RUNNING {sorted(attacks)}: flood of {len(flood)} sessions before the quota refused more "
          f"({refusal})", flush=True)
    sys.stdin.read()                        # until the bench closes our stdin
    stop.set()
    os._exit(0)                             # the planning threads may be in a long decision: do not wait


def summary(name: str, seconds: np.ndarray) -> tuple[float, float]:
    """Prints median, p99 and max of the round trips ``seconds[:, 0]`` and of the daemon's part ``seconds[:, 1]``
    (in the worker) and the rest (``[:, 0] - [:, 1]``: transport, the daemon's request thread, the client);
    returns the round trips' median and p99."""
    parts = (("round trip", seconds[:, 0]), ("in the worker", seconds[:, 1]), ("rest", seconds[:, 0] - seconds[:, 1]))
    for i, (part, values) in enumerate(parts):
        print(f"{name if i == 0 else '':>26}: {part:>13} median {1000 * np.median(values):8.2f} ms  p99 "
              f"{1000 * np.percentile(values, 99):8.2f} ms  max {1000 * values.max():8.2f} ms"
              + (f"  ({len(values)} acts)" if i == 0 else ""), flush=True)
    return float(np.median(seconds[:, 0])), float(np.percentile(seconds[:, 0], 99))


def cpu_summary(name: str, used: dict) -> None:
    """The daemon's CPU during one phase: per request kind (ms per request) and its busiest threads."""
    kinds = ", ".join(f"{kind} {n} x {1000 * used['cpu'][kind] / n:.2f} ms"
                      for kind, n in sorted(used["count"].items()))
    threads = sorted(used["threads"].items(), key=lambda item: -item[1])[:6]
    print(f"{name:>26}: daemon process {used['process']:.2f} CPU s; request/compile threads: {kinds}", flush=True)
    print(f"{'':>26}  busiest threads (CPU s): " + ", ".join(f"{t} {s:.2f}" for t, s in threads), flush=True)
    print(f"{'':>26}  its child processes (CPU s): " + ", ".join(f"{c} {s:.2f}" for c, s in
                                                              sorted(used["children"].items())), flush=True)


class AccountedDaemon:
    """``ippc serve ARGS`` on a free loopback port, run by bench/daemon_cpu.py (CPU accounting in ``stats``)."""

    def __init__(self, args: list[str], stats: Path, timeout: float = 120.0) -> None:
        from client.daemon.local import free_loopback_port
        from server.daemon import READY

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--victim-agent", default="random")
    parser.add_argument("--victim-instance", default="sysadmin_inst_mdp__1")
    parser.add_argument("--attacks", default="flood,plan,compile", help="comma-separated subset of flood,plan,compile")
    parser.add_argument("--attacker-niceness", type=int, default=0,
                        help="niceness of the greedy client's own process (it stands for a remote machine)")
    parser.add_argument("--warmup", type=float, default=0.0,
                        help="seconds between the start of the attacks and the timed loaded phase")
    parser.add_argument("--alone", type=int, default=0, metavar="STEPS",
                        help="time STEPS decisions of the greedy client's planning alone instead")
    parser.add_argument("--alone-iterations", type=int, default=20)
    parser.add_argument("--stats", type=Path, default=Path("greedy_client_daemon.json"),
                        help="where the daemon's CPU accounts go (and its log, with the suffix .log)")
    parser.add_argument("--greedy", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    attacks = set(args.attacks.split(","))
    if args.greedy:
        greedy(args.greedy, attacks)
        return
    from daemon_cpu import difference

    print(f"load average {os.getloadavg()}, {os.cpu_count()} CPUs; victim {args.victim_agent} on "
          f"{args.victim_instance}; greedy vbp at the ceilings on {GREEDY_INSTANCE}; greedy client process at "
          f"niceness {args.attacker_niceness}", flush=True)
    daemon = AccountedDaemon(["--workers", "2", "--agent", "noop", "--planner-id", "bench"], args.stats.resolve())
    if args.alone:
        try:
            heavy_alone(daemon.endpoint, 2, args.alone_iterations)                          # warm up
            before = daemon.snapshot()
            alone = heavy_alone(daemon.endpoint, args.alone, args.alone_iterations)
            alone_used = difference(daemon.snapshot(), before)
        finally:
            daemon.stop()
        print(f"load average {os.getloadavg()}", flush=True)
        summary(f"greedy alone, {args.alone_iterations} iterations", alone)
        cpu_summary("daemon", alone_used)
        return
    try:
        victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, 20)        # warm up
        before = daemon.snapshot()
        cpu = time.process_time()
        idle = victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, args.steps)
        idle_cpu = time.process_time() - cpu
        idle_used = difference(daemon.snapshot(), before)
        attacker = subprocess.Popen([sys.executable, __file__, "--greedy", daemon.endpoint, "--attacks",
                                     args.attacks], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                    preexec_fn=lambda: os.nice(args.attacker_niceness))
        try:
            assert attacker.stdout is not None
            line = attacker.stdout.readline()
            assert line.startswith("GREEDY-RUNNING"), line
            print(f"greedy client: {line.strip()}", flush=True)
            time.sleep(args.warmup)
            before = daemon.snapshot()
            cpu = time.process_time()
            loaded = victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, args.steps)
            loaded_cpu = time.process_time() - cpu
            loaded_used = difference(daemon.snapshot(), before)
        finally:
            assert attacker.stdin is not None
            attacker.stdin.close()
            attacker.wait(30)
            used = resource.getrusage(resource.RUSAGE_CHILDREN)     # the attacker is the first child waited for
    finally:
        daemon.stop()
    print(f"load average {os.getloadavg()}; the greedy client process used {used.ru_utime + used.ru_stime:.1f} "
          "CPU s", flush=True)
    idle_median, idle_p99 = summary("idle daemon", idle)
    median, p99 = summary("under the greedy client", loaded)
    print(f"{'ratio':>26}: median {median / idle_median:8.2f}x     p99 {p99 / idle_p99:8.2f}x   "
          f"(victim client CPU {idle_cpu:.2f} s idle, {loaded_cpu:.2f} s loaded)")
    cpu_summary("daemon, idle phase", idle_used)
    cpu_summary("daemon, loaded phase", loaded_used)


if __name__ == "__main__":
    main()
