"""``ippc host``: serve rddlsim competition sessions on our simulator, every round stored (``client.rddlsim.host``)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from client.commands.arguments import require_at_least, require_positive
from planner.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "host", help="be an IPPC competition server (rddlsim protocol) for any client; rounds go to the store",
        description="Serve rddlsim-protocol competition sessions (PROST, rddlsim's Java client, 'ippc compete', any "
                    "IPPC client) on our simulator. Round k of a client's first session on an instance is simulated "
                    "with the seed of episode k-1 of 'ippc evaluate --seed SEED', so it faces the random numbers our "
                    "agents faced; every round is stored with all its steps as an episode of the run "
                    "host:CLIENT-NAME, for 'ippc leaderboard' and 'ippc replay --verify'. Ctrl-C or SIGTERM stops "
                    "it: the sessions in play end, their finished rounds stored.")
    p.add_argument("--instances", required=True, metavar="SPEC",
                   help="instances to serve, as for evaluate: ippc2011, sysadmin:1-3, ippc2011:1, a full name")
    p.add_argument("--rounds", type=int, default=30, help="rounds per session (default 30)")
    p.add_argument("--listen", default="127.0.0.1:2323", metavar="HOST:PORT",
                   help="address to listen on (default 127.0.0.1:2323, rddlsim's port; 0.0.0.0:2323 for every "
                        "interface; port 0 picks a free one)")
    p.add_argument("--db", required=True, type=Path, help="results store (SQLite; created if missing)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the episode seeds, as evaluate's (default 0)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="session time limit, from the connection (default: IPPC's 18 minutes for 30 rounds, "
                        "36 s per round)")
    p.add_argument("--grace", type=float, default=60.0, metavar="SECONDS",
                   help="how long past its time left a silent client keeps its session (default 60)")
    p.add_argument("--max-sessions", type=int, default=64, help="sessions in play at once (default 64)")
    p.set_defaults(func=run_host)


def run_host(args: argparse.Namespace) -> int:
    from client.rddlsim.bridge import parse_address
    from client.rddlsim.host import HostServer, default_time_limit
    from client.rddlsim.host_store import HostStore
    from client.rddlsim.hosted import host_instance
    from client.results.instances import parse_instance_spec

    address = parse_address(args.listen, "--listen", any_port=True)
    require_at_least(args.rounds, 1, "--rounds")
    require_at_least(args.max_sessions, 1, "--max-sessions")
    require_positive(args.time_limit, "--time-limit")
    require_positive(args.grace, "--grace")
    if args.seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
    refs = parse_instance_spec(args.instances)
    time_limit = args.time_limit if args.time_limit is not None else default_time_limit(args.rounds)
    store = HostStore(args.db, args.seed, f"rddlsim host {args.listen}")
    try:
        server = HostServer(address, {}, store, args.rounds, time_limit, grace=args.grace,
                            max_sessions=args.max_sessions)
    except OSError as exc:
        store.close()
        raise UsageError(f"cannot listen on {args.listen}: {exc.strerror or exc}") from None
    try:
        for ref in refs:
            print(f"compiling {ref.source}", flush=True)
            hosted = host_instance(ref)
            with store.open() as opened:
                opened.ensure_instance(hosted.record)
            server.instances[hosted.name] = hosted
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
        host, port = server.address
        print(f"ippc host: serving {len(server.instances)} instance(s), {args.rounds} rounds of {time_limit:g} s per "
              f"session, on {host}:{port}; results in {args.db}", flush=True)
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: server.stop())
        try:
            server.serve_forever()
        finally:
            signal.signal(signal.SIGTERM, previous)
    finally:
        server.close()
        store.close()
    return 0
