"""One competition session against pyRDDLGym's ``RDDLSimServer`` on loopback under the IPPC 2011 rule (18 minutes
for 30 rounds), played by ``ippc compete --local --preset competition`` or, with ``--daemon``, by ``ippc compete``
through a planner daemon (``ippc serve --preset competition``, started on a free loopback port; its decision log is
``DIR/daemon.log``).

    .venv/bin/python bench/competition_session.py --out DIR [--instance sysadmin_inst_mdp__1] [--rounds 30] \\
        [--session-seconds 1080] [--preset competition] [--seed 0] [--daemon]

pyRDDLGym's server writes the session length into ``session-init`` (``time-allowed``) but enforces no limit and
reports a constant ``time-left`` of 1000 ms, so the session is run this way: the server is pyRDDLGym's, unchanged
except that a subclass timestamps every message it sends on its own clock, counted from its accept; ``ippc
compete --framing newlines --session-seconds S`` counts the session's time from its connection, as rddlsim does;
afterwards the limit is checked on the server's timestamps, as rddlsim would have enforced it (after each step):
every round's ``round-end`` must have been sent within S seconds of the accept. The server plays ``horizon - 1``
turns per round (39 on the IPPC 2011 instances: 1,170 decisions in 30 rounds).

Prints per round the reward (client and server), the server's clock at the round's end, the median per-step budget
the round was given and the time left the client counted at its last decision; then the decision times (median,
max), the budget's spread and the time left at the session's end on both clocks. DIR gets the client's output
(``compete.log``), its transcript, the server's console (``server.log``) and its timestamps (``server.json``).
The exit status is 1 if the session failed or a round ended past the limit. The README's competition section has
a session's figures.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

from client.daemon.local import LocalDaemon
from planner.rddl import catalog

REPO = Path(__file__).resolve().parents[1]
ROUND_LINE = re.compile(r"^round (\d+): reward (\S+) in (\d+) turns.*?, ([\d.]+) s deciding"
                        r"(?:; per-step budget median ([\d.]+) s)?(?:, time left (-?[\d.]+) s)?")


def serve(domain: Path, instance: Path, rounds: int, session_seconds: float, port: int, seed: int,
          timings: Path) -> None:
    """Run pyRDDLGym's server for one session on 127.0.0.1:``port``; write the times (seconds since its accept) at
    which it sent each message, its per-round rewards and its total to ``timings`` (JSON)."""
    from pyRDDLGym.core.server import RDDLSimServer

    class TimedServer(RDDLSimServer):  # type: ignore[misc]
        """pyRDDLGym's server, timestamping what it sends; the protocol is its own."""

        accepted = 0.0
        sent: list[tuple[float, str]] = []

        def run_session(self, connection: socket.socket) -> None:
            self.accepted = time.monotonic()
            super().run_session(connection)

        def send_message(self, connection: socket.socket, msg: str) -> None:
            super().send_message(connection, msg)
            self.sent.append((time.monotonic() - self.accepted, msg[1:msg.index(">")]))

    server = TimedServer(str(domain), str(instance), rounds, int(session_seconds * 1000), port=port, seed=seed)
    server.run()
    timings.write_text(json.dumps({
        "round_ends": [t for t, tag in server.sent if tag == "round-end"],
        "session_end": next(t for t, tag in server.sent if tag == "session-end"),
        "round_rewards": [log[-1]["round_reward"] for log in server.logs],
        "total_reward": server.total_reward}))


def free_port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        return int(probe.getsockname()[1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder for the logs, transcript and timings")
    parser.add_argument("--instance", default="sysadmin_inst_mdp__1")
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--session-seconds", type=float, default=1080.0)
    parser.add_argument("--preset", default="competition")
    parser.add_argument("--seed", type=int, default=0, help="server seed and the agent's base seed")
    parser.add_argument("--daemon", action="store_true",
                        help="plan on a planner daemon started with --preset instead of in the client's process")
    parser.add_argument("--serve", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the server's child process
    args = parser.parse_args()
    files = catalog.find(args.instance)
    domain, instance = files.domain_path, files.instance_path
    args.out.mkdir(parents=True, exist_ok=True)
    timings = args.out / "server.json"
    if args.serve is not None:
        serve(domain, instance, args.rounds, args.session_seconds, args.serve, args.seed, timings)
        return 0

    timings.unlink(missing_ok=True)
    if not args.daemon:
        return session(args, ["--local"], timings)
    with LocalDaemon(["--preset", args.preset], log_path=args.out / "daemon.log") as daemon:
        return session(args, ["--endpoint", daemon.endpoint], timings)


def session(args: argparse.Namespace, planner: list[str], timings: Path) -> int:
    """Run the server's child process and ``ippc compete`` with ``planner`` (``--local`` or ``--endpoint E``)
    against it; print the report (``report``); the exit status."""
    port = free_port()
    with open(args.out / "server.log", "w") as server_log:
        server = subprocess.Popen([sys.executable, __file__, *sys.argv[1:], "--serve", str(port)], cwd=REPO,
                                  stdout=server_log, stderr=subprocess.STDOUT)
        command = [sys.executable, "-m", "client", "compete", "--server", f"127.0.0.1:{port}", "--instance",
                   args.instance, "--framing", "newlines", *planner, "--preset", args.preset, "--session-seconds",
                   str(args.session_seconds), "--evaluate-seeds", "--seed", str(args.seed), "--client-name",
                   f"ippc-{args.preset}", "--connect-timeout", "300", "--transcript",
                   str(args.out / "transcript.txt"), "--force"]
        print("$", " ".join(command[1:]), flush=True)
        lines: list[str] = []
        with open(args.out / "compete.log", "w") as log, \
                subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, text=True) as client:
            assert client.stdout is not None
            for line in client.stdout:
                print(line, end="", flush=True)
                log.write(line)
                lines.append(line)
        status = client.wait()
        try:
            server.wait(60)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    if status != 0 or not timings.exists():
        print(f"the session failed (ippc compete status {status}); see {args.out}", file=sys.stderr)
        return 1
    return report(lines, json.loads(timings.read_text()), args.session_seconds)


def report(lines: list[str], server: dict, limit: float) -> int:
    """Print the per-round table and the session's timing; 1 if a round ended past ``limit``."""
    rounds = [m.groups() for m in map(ROUND_LINE.match, lines) if m]
    print(f"\n{'round':>5} {'reward':>9} {'server':>9} {'turns':>5} {'deciding s':>10} {'ended at s':>10} "
          f"{'budget s':>8} {'left s':>8}")
    for (num, reward, turns, deciding, budget, left), served, ended in zip(
            rounds, server["round_rewards"], server["round_ends"], strict=True):
        print(f"{num:>5} {float(reward):9.2f} {served:9.2f} {turns:>5} {float(deciding):10.1f} {ended:10.1f} "
              f"{budget or '-':>8} {left or '-':>8}")
    late = [i + 1 for i, t in enumerate(server["round_ends"]) if t > limit]
    rewards = [float(r[1]) for r in rounds]
    timing = next((line.strip() for line in lines if line.startswith("time: ")), "time: (no summary)")
    print(f"\nmean reward {sum(rewards) / max(1, len(rewards)):.2f} over {len(rewards)} rounds "
          f"(server total {server['total_reward']:.2f})")
    print(timing)
    print(f"server clock: last round-end at {server['round_ends'][-1]:.1f} s, session-end at "
          f"{server['session_end']:.1f} s of {limit:g}: {limit - server['session_end']:.1f} s left")
    print(f"rounds ended past the limit: {late or 'none'}")
    return 1 if late else 0


if __name__ == "__main__":
    sys.exit(main())
