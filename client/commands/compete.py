"""``ippc compete``: play a competition session on an rddlsim (or pyRDDLGym) server with one of our agents."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO, cast

from client.commands.arguments import add_preset_argument, require_positive, selected_agent
from client.files import atomic_open, check_target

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
    add_preset_argument(p)
    p.add_argument("--lookahead", type=int, help="lookahead in decisions (planners only)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="agent option (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="agent seed; round r is played with seed SEED+r (default 0)")
    p.add_argument("--evaluate-seeds", action="store_true",
                   help="reset the agent before round r with the seed 'ippc evaluate --seed SEED' gives episode r-1 "
                        "of the instance (the seed 'ippc host --seed SEED' simulates a first session's round r with): "
                        "against ippc host the rounds are then exactly evaluate's episodes")
    p.add_argument("--step-seconds", type=float, default=None,
                   help="planning seconds per decision (default: the server's time left, minus a safety margin, over "
                        "the decisions left)")
    p.add_argument("--session-seconds", type=float, default=None,
                   help="the session's time limit, counted here from the connection, for servers that report no "
                        "time left (pyRDDLGym's; the IPPC 2011 rule: 1080 for 30 rounds)")
    p.add_argument("--reply-timeout", type=float, default=60.0,
                   help="seconds to wait for each server message (default 60)")
    p.add_argument("--transcript", metavar="FILE", type=Path,
                   help="write every message to FILE, one line each (C>S / S>C, seconds, Python string literal); "
                        "the file appears when the session ends, also when it fails")
    p.add_argument("--force", action="store_true", help="let --transcript replace a file that is not a transcript")
    p.add_argument("--connect-timeout", type=float, default=10.0,
                   help="seconds to keep retrying a refused connection (default 10)")
    p.set_defaults(func=run_compete)


def check_agent(agent: str, options: dict[str, object]) -> None:
    """``AgentError`` for an unknown agent, option or preset, or a bad option value."""
    from planner.agents import agent_class
    from planner.agents.base import resolve_options

    resolve_options(agent_class(agent), options)


def make_player_factory(args: argparse.Namespace, made: list[Player] | None = None
                        ) -> Callable[[SessionInfo], Player]:
    """The ``make_player`` callback for ``play_session`` chosen by the command line (the player it makes is
    appended to ``made``). Everything that can be checked before the session request is checked here, before the
    server starts counting time: the agent and its options with --local, a live planner daemon at the endpoint
    otherwise."""
    from client.rddlsim import players
    from server.config import DEFAULT_ENDPOINT

    chosen, options = selected_agent(args)
    local_agent: str = chosen or "vbp"
    agent: str | None = local_agent if args.local else chosen
    endpoint = args.endpoint or DEFAULT_ENDPOINT
    noop = agent == "noop" and not options
    if args.local:
        check_agent(local_agent, options)
    elif not noop:
        check_daemon(endpoint, args.connect_timeout)

    def make_player(info: SessionInfo) -> Player:
        round_seed = players.round_seeds(args.seed, info.instance if args.evaluate_seeds else None)
        source = "session-init" if info.task is not None else "the shipped catalog (the server sent no task)"
        print(f"session {info.session_id}: {info.num_rounds} rounds of {info.instance}, task from {source}",
              flush=True)
        if noop:
            player = players.noop_player(info)
        elif args.local:
            player = players.local_player(players.compile_task(info), local_agent, options, seed=args.seed,
                                          step_seconds=args.step_seconds, session_seconds=args.session_seconds,
                                          round_seed=round_seed, session_start=info.connected_at)
        else:
            player = players.daemon_player(info, endpoint=endpoint, agent=agent, options=options, seed=args.seed,
                                           step_seconds=args.step_seconds, client_name=args.client_name,
                                           session_seconds=args.session_seconds, round_seed=round_seed)
        if made is not None:
            made.append(player)
        return player

    return make_player


def check_daemon(endpoint: str, timeout: float) -> None:
    """``PlannerUnavailable`` unless a planner daemon is alive behind ``endpoint``."""
    from client.daemon.session import PlannerUnavailable, discover_planners

    if not discover_planners(endpoint, timeout):
        raise PlannerUnavailable(f"no planner daemon is alive behind {endpoint}; start one with 'ippc serve', or "
                                 "play with --local")


def is_transcript(path: Path) -> bool:
    """Whether ``path`` is empty or starts like a transcript this command wrote (``C>S t=...``)."""
    with open(path, "rb") as stream:
        head = stream.read(8)
    return head == b"" or head[:6] in (b"C>S t=", b"S>C t=")


def describe_rounds(numbers: list[int]) -> str:
    """``[2, 3, 4, 7]`` -> ``rounds 2-4, 7``."""
    spans: list[list[int]] = []
    for n in numbers:
        if spans and n == spans[-1][1] + 1:
            spans[-1][1] = n
        else:
            spans.append([n, n])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in spans)
    return ("round " if len(numbers) == 1 else "rounds ") + text


def run_compete(args: argparse.Namespace) -> int:
    from client.rddlsim.bridge import RoundResult, SessionResult, parse_address, play_session
    from client.rddlsim.protocol import RDDLSimError

    address = parse_address(args.server)
    require_positive(args.reply_timeout, "--reply-timeout")
    require_positive(args.connect_timeout, "--connect-timeout")
    require_positive(args.step_seconds, "--step-seconds")
    require_positive(args.session_seconds, "--session-seconds")
    if args.transcript is not None:
        check_target(args.transcript, is_transcript, "a transcript", force=args.force, flag="--transcript")
    made: list[Player] = []
    make_player = make_player_factory(args, made)

    shown: list[RoundResult] = []

    def show_round(r: RoundResult) -> None:
        shown.append(r)
        check = "" if r.consistent else f"  (immediate rewards add up to {r.reward_sum!r}!)"
        cut = f" (cut by the session time limit, time-left {r.time_left_ms:g} ms)" if r.cut else ""
        timing = made[0].round_summary() if made else ""
        print(f"round {r.round_num}: reward {r.reward_text or repr(r.reward)} in {r.turns} turns{cut}, "
              f"{r.decision_seconds:.2f} s deciding{'; ' + timing if timing else ''}{check}", flush=True)

    def show_total(result: SessionResult) -> None:
        n = len(result.rounds)
        server = result.total_reward is not None
        total = (result.total_text or repr(result.total_reward)) if server else repr(result.round_total)
        value = result.total_reward if result.total_reward is not None else result.round_total
        mean = f", mean {value / n:g} per round" if n else ""
        source = "server total" if server else "sum of the rounds played"
        print(f"session total: {total} over {n} round{'' if n == 1 else 's'} ({source}{mean})")
        if result.time_limited:
            parts = [f"{describe_rounds(result.cut_rounds)} cut short"] if result.cut_rounds else []
            parts += [f"{describe_rounds(result.unplayed_rounds)} not played"] if result.unplayed_rounds else []
            print(f"the server's time limit ended the session: {'; '.join(parts)}")
        if not result.total_consistent:
            print(f"warning: the server's total {total} differs from the sum of its round rewards "
                  f"{result.round_total!r}", file=sys.stderr)

    def show_time() -> None:
        summary = made[0].summary() if made else ""
        if summary:
            print(f"time: {summary}")

    with contextlib.ExitStack() as stack:
        transcript = None if args.transcript is None else cast(TextIO, stack.enter_context(
            atomic_open(args.transcript, "w", commit_on_error=True, encoding="utf-8")))
        try:
            result = play_session(address, args.instance, make_player, client_name=args.client_name,
                                  framing=args.framing, connect_timeout=args.connect_timeout,
                                  reply_timeout=args.reply_timeout, on_round=show_round, transcript=transcript)
        except RDDLSimError as exc:
            partial = exc.partial
            if not isinstance(partial, SessionResult) or partial.info is None:
                raise  # no session was opened (no server, unknown instance): a user error, status 2
            for r in partial.rounds[len(shown):]:
                show_round(r)
            if partial.rounds:
                show_total(partial)
            show_time()
            print(f"ippc: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
    show_total(result)
    show_time()
    return 0
