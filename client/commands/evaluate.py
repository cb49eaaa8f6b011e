"""``ippc evaluate`` (episodes into an SQLite store), ``ippc replay`` (re-simulate stored episodes) and
``ippc leaderboard`` (mean ± SE, IPPC 2011 scores, tables and plots)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from client.commands.arguments import check_preset, require_at_least, require_positive
from planner.errors import UsageError

if TYPE_CHECKING:
    from client.results.episodes import EpisodeRunner

DEFAULT_AGENTS = "vbp,vilp,arollout,sogbofa,noop,random"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="play episodes of agents on instances and store them in SQLite",
                       description="Play --episodes episodes of every agent (and every lookahead of the planners) on "
                                   "every instance; episode e of an instance has the same simulator seed for every "
                                   "agent. Each finished episode is stored at once, so rerunning the same command "
                                   "resumes where it stopped. An agent that raises fails only its episode (stored "
                                   "with the error); the exit status is then 1.")
    p.add_argument("--agents", default=None, help=f"comma-separated agents or presets (default {DEFAULT_AGENTS}, or "
                   "none with --preset)")
    p.add_argument("--preset", action="append", default=[], metavar="NAME",
                   help="also evaluate this named configuration (repeatable; e.g. competition, see 'ippc agents'); "
                        "its options take --option NAME.KEY=VALUE")
    p.add_argument("--instances", required=True, metavar="SPEC",
                   help="ippc2011, a domain (sysadmin), DOMAIN:1-10, DOMAIN:1,3, ippc2011:1 (instance 1 of every "
                        "domain), full names, .npz files; "
                        "comma separated, e.g. sysadmin:1-10,game_of_life:1")
    p.add_argument("--episodes", type=int, default=30, help="episodes per run and instance (default 30)")
    p.add_argument("--lookahead", default="4,9",
                   help="lookaheads of the planners, comma separated (default 4,9: the paper's protocol)")
    p.add_argument("--db", type=Path, required=True, help="the SQLite results store (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the episode seeds (default 0)")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel episodes: spawned processes with --local, else concurrent daemon sessions "
                        "(and the workers of the daemon started for the evaluation); default 1")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--local", action="store_true", help="run agents in-process instead of in planner daemons")
    where.add_argument("--endpoint", help="use the planner daemons running behind this Zenoh endpoint (default: start "
                                          "one daemon on a free loopback port for this evaluation)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh client config for --endpoint (TLS, auth)")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="seconds to wait for a daemon's answer before giving up (default 120)")
    p.add_argument("--option", action="append", default=[], metavar="AGENT.KEY=VALUE",
                   help="agent option, e.g. vbp.damping=0.5 (repeatable)")
    p.add_argument("--step-seconds", type=float, help="time budget per decision (default: none, plan to completion)")
    p.add_argument("--retry-failed", action="store_true", help="play again the episodes stored as failed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_evaluate)

    p = sub.add_parser("replay", help="re-simulate stored episodes from their seeds and actions")
    p.add_argument("--db", type=Path, required=True, help="the SQLite results store")
    p.add_argument("--run", type=int, help="run id (see 'ippc leaderboard --runs'; default with --sample: every run)")
    p.add_argument("--episode", type=int, help="episode index (default: every episode of the run)")
    p.add_argument("--instance", help="only this instance")
    p.add_argument("--sample", type=int, metavar="N",
                   help="only N episodes drawn uniformly without replacement from the selection (all runs unless "
                        "--run); the draw depends only on --seed and the store")
    p.add_argument("--seed", type=int, default=0, help="seed of the --sample draw (default 0)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--verify", action="store_true", help="check trajectories and returns are identical (default)")
    mode.add_argument("--show", action="store_true", help="print readable trajectories")
    p.set_defaults(func=run_replay)

    p = sub.add_parser("leaderboard", help="per-instance mean ± SE, IPPC 2011 scores with bootstrap SE and resolved "
                                           "ranks, Markdown/CSV and plots",
                       description="Competitors are ranked only where the bootstrap resolves them; references "
                                   "(exact, exact@K, noop, random) are shown apart and never ranked. The output says "
                                   "where floors and ceilings come from and the rank rule.")
    p.add_argument("--db", type=Path, required=True, help="the SQLite results store")
    p.add_argument("--out", type=Path, help="write leaderboard.md, instances.csv, domains.csv, returns.png and "
                                            "scores.png here (per-lookahead: the same names with _per_lookahead)")
    p.add_argument("--ceiling", default="best", metavar="best|exact|FILE",
                   help="best: the best competitor mean per instance (IPPC 2011); exact: the shipped exact optima "
                        "where known, else best; or a CSV domain,instance,ceiling (else best)")
    p.add_argument("--protocol", choices=("best-lookahead", "per-lookahead"), default="best-lookahead",
                   help="best-lookahead: per instance and agent the better of its lookaheads (the paper's protocol)")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                   help="bootstrap resamples of the episodes for the standard errors and ranks (default 1000)")
    p.add_argument("--bootstrap-seed", type=int, default=0, metavar="S", help="seed of the resampling (default 0)")
    p.add_argument("--convergence", action="store_true",
                   help="show the fraction of decisions that converged (agents reporting it) in the tables")
    p.add_argument("--domain-order", metavar="D1,D2,...",
                   help="panel order of returns.png (default: by increasing mean H_MDP of the domain, the paper's "
                        "Figure 3 order); unlisted domains follow by name")
    p.add_argument("--runs", action="store_true", help="also list the stored runs with their ids")
    p.set_defaults(func=run_leaderboard)


def run_evaluate(args: argparse.Namespace) -> int:
    from client.results.episodes import RunnerUnavailable
    from client.results.evaluate import evaluate, plan_jobs
    from client.results.instances import parse_instance_spec
    from client.results.runs import code_version, parse_agent_options, parse_int_list, run_specs
    from client.results.store import Store

    presets = [check_preset(name) for name in args.preset]
    listed = args.agents if args.agents is not None else ("" if args.preset else DEFAULT_AGENTS)
    agents = [a.strip() for a in listed.split(",") if a.strip()] + presets
    if not agents:
        raise UsageError("--agents: give at least one agent")
    specs = run_specs(agents, parse_int_list(args.lookahead, "--lookahead"), parse_agent_options(args.option, agents))
    refs = parse_instance_spec(args.instances)
    require_at_least(args.episodes, 1, "--episodes")  # every argument is checked before the store is created
    require_at_least(args.workers, 1, "--workers")
    require_positive(args.step_seconds, "--step-seconds")
    require_positive(args.timeout, "--timeout")
    version = code_version()
    try:
        with (Store(args.db) as store, tempfile.TemporaryDirectory(prefix="ippc-mdps-") as mdp_dir,
              _runner(args, version, [r.source for r in refs if r.is_file]) as runner):
            jobs, summary = plan_jobs(store, specs, refs, args.episodes, args.seed, runner.transport,
                                      args.retry_failed, args.step_seconds, Path(mdp_dir), not args.no_progress)
            print(f"{len(specs)} runs x {len(refs)} instances x {args.episodes} episodes: {summary.planned} planned, "
                  f"{summary.skipped} already stored, {len(jobs)} to play ({runner.transport})", file=sys.stderr)
            evaluate(store, runner, jobs, summary, args.retry_failed, progress=not args.no_progress)
    except RunnerUnavailable as exc:
        print(f"ippc: error: {exc}\nippc: the episodes stored so far are kept; rerun the command to resume",
              file=sys.stderr)
        return 2
    overruns = f"; {summary.overruns} decisions were noop after a deadline overrun" if summary.overruns else ""
    print(f"played {summary.played} episodes ({summary.failed} failed{overruns}) into {args.db}")
    return 1 if summary.failed else 0


@contextlib.contextmanager
def _runner(args: argparse.Namespace, version: str, mdp_files: list[str]) -> Iterator[EpisodeRunner]:
    """The episode runner: in-process (--local), daemons behind --endpoint, or a daemon started for this run."""
    from client.daemon.local import LocalDaemon
    from client.daemon.session import PlannerUnavailable
    from client.results.episodes import RunnerUnavailable
    from client.results.runners import DaemonRunner, InProcessRunner, ProcessPoolRunner

    if args.local:
        yield InProcessRunner(version) if args.workers == 1 else ProcessPoolRunner(version, args.workers)
    elif args.endpoint:
        runner = DaemonRunner(version, args.endpoint, args.workers, args.timeout, args.zenoh_config)
        ids = runner.check()
        print(f"planner daemons behind {args.endpoint}: {', '.join(ids)}", file=sys.stderr)
        yield runner
    else:
        serve_args = ["--workers", str(args.workers), "--planner-id", f"evaluate-{os.getpid()}"]
        for path in mdp_files:
            serve_args += ["--mdp", path]
        try:
            daemon = LocalDaemon(serve_args, timeout=90.0)
        except PlannerUnavailable as exc:
            raise RunnerUnavailable(f"the local planner daemon did not start: {exc}") from None
        with daemon:
            runner = DaemonRunner(version, daemon.endpoint, args.workers, args.timeout)
            runner.transport = "zenoh (daemon started for the evaluation)"
            yield runner


def run_replay(args: argparse.Namespace) -> int:
    from client.results.replay import describe_trajectory, first_difference, mdp_for, resimulate, select_episodes
    from client.results.store import Store

    with Store(args.db, create=False, readonly=True) as store:
        episodes = select_episodes(store, args.run, args.episode, args.instance, args.sample, args.seed)
        mdps = {name: mdp_for(store, name, lambda text: print(f"warning: {text}", file=sys.stderr))
                for name in dict.fromkeys(e.instance for e in episodes)}
        bad = 0
        for episode in episodes:
            mdp, steps = mdps[episode.instance], store.steps(episode.id)
            if args.show:
                replay = resimulate(mdp, episode.seed, [s.action for s in steps])
                for line in describe_trajectory(mdp, episode, replay, [s.action for s in steps]):
                    print(line)
            problem = first_difference(mdp, episode, steps)
            where = f"episode {episode.index} of run {episode.run_id} on {episode.instance} (seed {episode.seed})"
            if problem:
                bad += 1
                print(f"MISMATCH {where}: {problem}", file=sys.stderr)
            elif not args.show:
                cut = f" (cut at step {episode.cut_at}: {episode.cut_reason})" if episode.status == "cut" else ""
                print(f"ok {where}: {len(steps)} steps{cut}, return {episode.total}")
    if bad:
        print(f"{bad} of {len(episodes)} episodes do not replay identically", file=sys.stderr)
        return 1
    print(f"{len(episodes)} episodes replay identically")
    return 0


def run_leaderboard(args: argparse.Namespace) -> int:
    from client.commands.runs import runs_table
    from client.results.leaderboard import build
    from client.results.plots import panel_order
    from client.results.render import render_text, write_outputs
    from client.results.store import Store

    with Store(args.db, create=False, readonly=True) as store:
        if args.runs:
            print(runs_table(store))
            print()
        board = build(store, args.protocol, args.ceiling, resamples=args.bootstrap, seed=args.bootstrap_seed)
    order = panel_order(board, [d.strip() for d in args.domain_order.split(",") if d.strip()]
                        if args.domain_order else None)
    print(render_text(board, args.convergence))
    if args.out:
        for path in write_outputs(board, args.out, args.convergence, order):
            print(f"wrote {path}")
    return 0
