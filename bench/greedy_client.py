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
  (compilations started, then cancelled: the compiler process is killed and restarted each time).

``--attacks`` runs a subset (to tell which attack costs what).

The greedy client is one program: every request names it the same way (``client_identity("greedy")``), as
``PlannerSession`` does. (A client that invents a new name per session escapes the per-client quotas; see the
threat model in docker/README.md.)

Prints the median and the 99th percentile of both phases and their ratios (the target: within 2x), with the
machine's load average: the machine may be shared, so compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GREEDY_INSTANCE = "crossing_traffic_inst_mdp__10"


def victim_latencies(endpoint: str, agent: str, instance: str, steps: int) -> np.ndarray:
    """Seconds of ``steps`` act round trips of one session (episodes played back to back on the local simulator)."""
    from client.daemon.session import PlannerSession
    from planner.rddl import catalog
    from planner.simulator import Simulator

    mdp = catalog.load(instance)
    seconds: list[float] = []
    with PlannerSession(endpoint=endpoint, instance=instance, agent=agent, timeout=120, client_name="victim") as s:
        episode = 0
        while len(seconds) < steps:
            sim = Simulator(mdp, episode)
            state = sim.reset()
            s.start_episode(episode)
            for t in range(mdp.horizon):
                start = time.perf_counter()
                reply = s.act(t, state, mdp.horizon - t)
                seconds.append(time.perf_counter() - start)
                assert "fallback" not in reply.diagnostics, reply.diagnostics
                state, _ = sim.step(state, reply.action_index, t)
                if len(seconds) == steps:
                    break
            episode += 1
    return np.array(seconds)


def greedy(endpoint: str, attacks: set[str]) -> None:
    """The greedy client (run as its own process): prints ``GREEDY-RUNNING`` once every attack is under way."""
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

    def send(**body: object) -> P.Reply:
        replies = list(zs.get(f"ippc/planner/{planner}/rpc", payload=json.dumps({"schema": P.SCHEMA, **body}),
                              timeout=60))
        return P.decode_reply(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else P.ErrorReply("?")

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
            send(type="open", domain_text=SYSADMIN_DOMAIN, instance_text=sysadmin_instance(400), client=me)
            send(type="open", domain_text=SYSADMIN_DOMAIN, instance_text=slow + f"// {k}\n", client=me, timeout=1.0)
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
    median, p99 = float(np.median(seconds)), float(np.percentile(seconds, 99))
    print(f"{name:>26}: median {1000 * median:8.2f} ms  p99 {1000 * p99:8.2f} ms  max {1000 * seconds.max():8.2f} ms"
          f"  ({len(seconds)} acts)", flush=True)
    return median, p99


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--victim-agent", default="random")
    parser.add_argument("--victim-instance", default="sysadmin_inst_mdp__1")
    parser.add_argument("--attacks", default="flood,plan,compile", help="comma-separated subset of flood,plan,compile")
    parser.add_argument("--greedy", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    attacks = set(args.attacks.split(","))
    if args.greedy:
        greedy(args.greedy, attacks)
        return
    from client.daemon.local import LocalDaemon

    print(f"load average {os.getloadavg()}, {os.cpu_count()} CPUs; victim {args.victim_agent} on "
          f"{args.victim_instance}; greedy vbp at the ceilings on {GREEDY_INSTANCE}", flush=True)
    with LocalDaemon(["--workers", "2", "--agent", "noop", "--planner-id", "bench"], timeout=120) as daemon:
        victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, 20)        # warm up
        cpu = time.process_time()
        idle = victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, args.steps)
        idle_cpu = time.process_time() - cpu
        attacker = subprocess.Popen([sys.executable, __file__, "--greedy", daemon.endpoint, "--attacks",
                                     args.attacks], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            assert attacker.stdout is not None
            line = attacker.stdout.readline()
            assert line.startswith("GREEDY-RUNNING"), line
            print(f"greedy client: {line.strip()}", flush=True)
            cpu = time.process_time()
            loaded = victim_latencies(daemon.endpoint, args.victim_agent, args.victim_instance, args.steps)
            loaded_cpu = time.process_time() - cpu
        finally:
            assert attacker.stdin is not None
            attacker.stdin.close()
            attacker.wait(30)
    print(f"load average {os.getloadavg()}", flush=True)
    idle_median, idle_p99 = summary("idle daemon", idle)
    median, p99 = summary("under the greedy client", loaded)
    print(f"{'ratio':>26}: median {median / idle_median:8.2f}x     p99 {p99 / idle_p99:8.2f}x   "
          f"(victim client CPU {idle_cpu:.2f} s idle, {loaded_cpu:.2f} s loaded)")


if __name__ == "__main__":
    main()
