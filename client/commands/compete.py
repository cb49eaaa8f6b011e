"""``ippc compete``: play a competition session on an rddlsim (or pyRDDLGym) server with one of our agents."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from client.commands.arguments import agent_options
from planner.errors import UsageError

if TYPE_CHECKING:
    from client.rddlsim.bridge import Player, SessionInfo


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compete", help="play a session on an IPPC competition server (rddlsim XML protocol)",
        description="Connect to an rddlsim competition server (or pyRDDLGym's RDDLSimServer), play every round of "
                    "INSTANCE and print the per-round rewards and the session total. Decisions come from the planner "
                    "daemon (--endpoint) or, with --local, from an agent in this process.")
    p.add_argument("--server", required=True, metavar="HOST:PORT", help="competition server, e.g. 127.0.0.1:2323")
    p.add_argument("--instance", required=True, help="instance (problem) name, e.g. sysadmin_inst_mdp__1")
    p.add_argument("--framing", choices=("nul", "newlines", "auto"), default="nul",
                   help="message terminator: nul for rddlsim (default), newlines for pyRDDLGym's server, or auto")
    p.add_argument("--client-name", default="ippc", help="client name the server logs and scores (default ippc)")
    p.add_argument("--endpoint", default=None, metavar="ZENOH",
                   help="planner daemon endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--local", action="store_true", help="plan in this process instead of on the planner daemon")
    p.add_argument("--agent", default=None,
                   help="agent name (default: the daemon's default agent; vbp with --local; see 'ippc agents')")
    p.add_argument("--lookahead", type=int, help="lookahead in decisions (planners only)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="agent option (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="agent seed; round r is played with seed SEED+r (default 0)")
    p.add_argument("--step-seconds", type=float, default=None,
                   help="planning seconds per decision (default: the server's time left over the decisions left)")
    p.add_argument("--reply-timeout", type=float, default=60.0,
                   help="seconds to wait for each server message (default 60)")
    p.add_argument("--transcript", metavar="FILE",
                   help="write every message to FILE, one line each (C>S / S>C, seconds, Python string literal)")
    p.add_argument("--connect-timeout", type=float, default=10.0,
                   help="seconds to keep retrying a refused connection (default 10)")
    p.set_defaults(func=run_compete)


def check_agent(agent: str, options: dict[str, object]) -> None:
    """``AgentError`` for an unknown agent, an undeclared option or a bad option value."""
    from planner.agents import AgentError, agent_class

    declared = {opt.name: opt for opt in agent_class(agent).options}
    for key, value in options.items():
        if key not in declared:
            raise AgentError(f"agent {agent}: unknown option {key}; options are {', '.join(sorted(declared))}")
        declared[key].parse(value)


def make_player_factory(args: argparse.Namespace) -> Callable[[SessionInfo], Player]:
    """The ``make_player`` callback for ``play_session`` chosen by the command line."""
    from client.rddlsim import players

    options = agent_options(args)
    local_agent: str = args.agent or "vbp"
    agent: str | None = local_agent if args.local else args.agent
    if args.local:  # bad agent names and options fail before the server starts counting time
        check_agent(local_agent, options)

    def make_player(info: SessionInfo) -> Player:
        source = "session-init" if info.task is not None else "the shipped catalog (the server sent no task)"
        print(f"session {info.session_id}: {info.num_rounds} rounds of {info.instance}, task from {source}",
              flush=True)
        if agent == "noop" and not options:
            return players.noop_player(info)
        if args.local:
            return players.local_player(players.compile_task(info), local_agent, options, seed=args.seed,
                                        step_seconds=args.step_seconds)
        from server.config import DEFAULT_ENDPOINT

        return players.daemon_player(info, endpoint=args.endpoint or DEFAULT_ENDPOINT, agent=agent,
                                     options=options, seed=args.seed, step_seconds=args.step_seconds,
                                     client_name=args.client_name)

    return make_player


def run_compete(args: argparse.Namespace) -> int:
    from client.rddlsim.bridge import RoundResult, SessionResult, parse_address, play_session
    from client.rddlsim.protocol import RDDLSimError

    address = parse_address(args.server)
    for name in ("reply_timeout", "connect_timeout"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive")
    if args.step_seconds is not None and not args.step_seconds > 0:
        raise UsageError("--step-seconds must be positive")

    shown: list[RoundResult] = []

    def show_round(r: RoundResult) -> None:
        shown.append(r)
        check = "" if r.consistent else f"  (immediate rewards add up to {r.reward_sum:g}!)"
        print(f"round {r.round_num}: reward {r.reward:g} in {r.turns} turns, {r.decision_seconds:.2f} s deciding"
              f"{check}", flush=True)

    def show_total(result: SessionResult) -> None:
        n = len(result.rounds)
        total = result.total_reward if result.total_reward is not None else result.round_total
        mean = f", mean {total / n:g} per round" if n else ""
        source = "server total" if result.total_reward is not None else "sum of the rounds played"
        print(f"session total: {total:g} over {n} round{'' if n == 1 else 's'} ({source}{mean})")
        if result.total_reward is not None and not result.consistent:
            print(f"warning: the server's total {result.total_reward:g} differs from the sum of its round rewards "
                  f"{result.round_total:g}", file=sys.stderr)

    transcript = open(args.transcript, "w", encoding="utf-8") if args.transcript else None  # noqa: SIM115
    try:
        result = play_session(address, args.instance, make_player_factory(args), client_name=args.client_name,
                              framing=args.framing, connect_timeout=args.connect_timeout,
                              reply_timeout=args.reply_timeout, on_round=show_round, transcript=transcript)
    except RDDLSimError as exc:
        partial = exc.partial
        if isinstance(partial, SessionResult) and partial.rounds:
            for r in partial.rounds[len(shown):]:
                show_round(r)
            show_total(partial)
        print(f"ippc: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if transcript is not None:
            transcript.close()
    show_total(result)
    return 0
