"""``ippc serve`` (the planner daemon), ``ippc router`` (a Zenoh router in Python) and ``ippc planners`` (the live
daemons behind an endpoint). See server/daemon.py, server/config.py and docker/README.md."""

from __future__ import annotations

import argparse
import os
import sys

from client.commands.arguments import add_agent_arguments, require_positive, selected_agent


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the planner daemon over Zenoh",
                       description="Serve planning sessions over Zenoh. Settings come from built-in defaults, then "
                                   "the config file's plugins/ippc section, then these flags.")
    add_agent_arguments(p, default_agent="vbp")
    p.set_defaults(agent=None)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. a router (repeatable)")
    p.add_argument("--mode", choices=("peer", "client"), help="Zenoh mode (default peer; client needs --connect)")
    p.add_argument("--config", metavar="FILE.json5", help="Zenoh config file with daemon settings in plugins/ippc")
    p.add_argument("--workers", type=int, help="planning processes (default 1)")
    p.add_argument("--planner-id", help="planner id used in the keys ippc/planner/<id>/... (default host-pid-xxxx)")
    p.add_argument("--step-seconds", type=float, help="per-step planning budget in seconds (default: from time left)")
    p.add_argument("--session-ttl", type=float, help="idle sessions expire after this many seconds (default 900)")
    p.add_argument("--shutdown-grace", type=float, help="seconds in-flight steps get on SIGINT/SIGTERM (default 5)")
    p.add_argument("--log-file", help="write the JSON decision log here instead of stderr")
    p.add_argument("--mdp", action="append", metavar="FILE.npz",
                   help="also serve this compiled FactoredMDP under its name (repeatable)")
    p.set_defaults(func=run_serve)

    p = sub.add_parser("router", help="run a Zenoh router (for machines without zenohd)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447, e.g. tcp/0.0.0.0:7447)")
    p.add_argument("--config", metavar="FILE.json5", help="Zenoh config file (TLS, credentials, access control)")
    p.set_defaults(func=run_router)

    p = sub.add_parser("planners", help="list the planner daemons alive behind an endpoint")
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="daemon or router endpoint")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers (default 3)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh config of the client (TLS, credentials)")
    p.set_defaults(func=run_planners)


def run_serve(args: argparse.Namespace) -> int:
    from server.config import load_config
    from server.daemon import serve

    cfg, settings = load_config(args.config, listen=args.listen, connect=args.connect, mode=args.mode)
    agent, options = selected_agent(args)
    settings = settings.with_overrides(
        agent=agent, options=options or None, workers=args.workers, planner_id=args.planner_id,
        step_seconds=args.step_seconds, session_ttl=args.session_ttl, shutdown_grace=args.shutdown_grace,
        log_file=args.log_file, mdp_files=args.mdp)
    status = serve(settings, cfg)
    # The daemon has stopped all it owns (workers, compilers, requests, its zenoh session, the log). Finalizing the
    # interpreter now can still abort the process ("FATAL: exception not rethrown", exit status -6): a zenoh runtime
    # thread that calls back into Python is force-unwound through Rust frames, which swallow the unwind. Leave at once.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def run_router(args: argparse.Namespace) -> int:
    from server.config import load_config
    from server.router import run_router as route

    cfg, _ = load_config(args.config, listen=args.listen)
    return route(cfg)


def run_planners(args: argparse.Namespace) -> int:
    from client.daemon.session import planner_status

    require_positive(args.timeout, "--timeout")
    rows = planner_status(args.endpoint, args.timeout, args.zenoh_config)
    if not rows:
        print(f"no planner daemon is alive behind {args.endpoint}")
        return 1
    print(f"{'planner':40} {'agent':10} {'workers':>7} {'sessions':>8} {'compiles':>8}")
    for row in rows:
        if "error" in row:
            print(f"{row['planner']:40} {row['error']}")
        else:
            print(f"{row['planner']:40} {row['agent']:10} {row['workers']:7d} {row['sessions']:8d} "
                  f"{row['compiles']:8d}")
    return 0
