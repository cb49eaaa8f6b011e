"""``ippc play``: simulate episodes locally with a planner daemon choosing the actions."""

from __future__ import annotations

import argparse

from client.commands.arguments import (
    add_agent_arguments,
    add_instance_argument,
    check_lookahead,
    require_at_least,
    require_positive,
    resolve,
    selected_agent,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("play", help="play episodes against a planner daemon (the simulator runs here)")
    add_instance_argument(p, served=" (a .npz must be served by the daemon, --mdp; RDDL files are sent to the daemon "
                                 "to compile)")
    add_agent_arguments(p, default_agent="vbp")
    p.set_defaults(agent=None)
    p.add_argument("--episodes", type=int, default=30, help="number of episodes (default 30)")
    p.add_argument("--seed", type=int, default=0, help="base seed; episode e uses seed + e (default 0)")
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="daemon or router endpoint")
    p.add_argument("--planner-id", help="use this daemon (default: the least loaded one alive)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for any daemon answer (default 30)")
    p.add_argument("--step-seconds", type=float, help="planning budget per decision (default: the daemon's)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh config of the client (TLS, credentials)")
    p.add_argument("--reconnect", type=float, default=0.0, metavar="SECONDS",
                   help="if the daemon dies, wait this long for one to come back and resume the episode")
    p.set_defaults(func=run_play)


def run_play(args: argparse.Namespace) -> int:
    """Play the episodes; exit status 1 if any of them failed (an agent that failed a decision)."""
    from client.daemon.play import play
    from client.results.instances import load_mdp
    from planner.rddl import read_rddl

    require_at_least(args.episodes, 1, "--episodes")
    require_positive(args.timeout, "--timeout")
    require_positive(args.step_seconds, "--step-seconds")
    ref = resolve(args.instance)
    mdp = load_mdp(ref)
    files = ref.rddl_files
    rddl = (read_rddl(files[0]), read_rddl(files[1])) if files is not None else None
    agent, options = selected_agent(args)
    check_lookahead(options, mdp)
    agent_label = args.preset or agent or "the daemon's default agent"

    def show(e: int, played) -> None:
        ep = played.episode
        seconds = ep.decision_seconds
        planners = ",".join(dict.fromkeys(played.planners))
        if played.failed:
            print(f"episode {e:3d}  seed {ep.seed:6d}  FAILED after {len(ep.actions)} steps: {played.error}  planner "
                  f"{planners}", flush=True)
            return
        extra = f"  reconnects {played.reconnects}" if played.reconnects else ""
        extra += f"  noop after deadline overrun {played.fallbacks}" if played.fallbacks else ""
        print(f"episode {e:3d}  seed {ep.seed:6d}  return {ep.total:12.4f}  decision mean "
              f"{1000 * seconds.mean():8.2f} ms  max {1000 * seconds.max():8.2f} ms  planner {planners}{extra}",
              flush=True)

    print(f"{mdp.name}: {args.episodes} episodes, {agent_label}, via {args.endpoint}")
    report = play(mdp, episodes=args.episodes, seed=args.seed, endpoint=args.endpoint, agent=agent,
                  options=options, rddl=rddl, planner_id=args.planner_id, timeout=args.timeout,
                  zenoh_config=args.zenoh_config, reconnect_seconds=args.reconnect,
                  step_seconds=args.step_seconds, on_episode=show)
    played = [e for e in report.episodes if not e.failed]
    decisions = sum(len(e.episode.actions) for e in report.episodes)
    overruns = sum(e.fallbacks for e in report.episodes)
    print(f"noop after deadline overrun: {overruns} of {decisions} decisions")
    if played:
        mean, se = report.mean_se()
        all_seconds = sorted(s for e in played for s in e.episode.decision_seconds)
        print(f"{report.instance} {report.agent}: mean return {mean:.4f} ± {se:.4f} (SE, {len(played)} episodes); "
              f"median decision {1000 * all_seconds[len(all_seconds) // 2]:.2f} ms")
    if report.failed:
        print(f"{report.instance} {report.agent}: {len(report.failed)} of {len(report.episodes)} episodes FAILED "
              f"(the agent failed a decision; see above and the daemon's log)")
        return 1
    return 0
