"""Our own client against ``ippc host``, per instance: the totals the client read, the server sent and the store holds,
whether the hosted rounds equal ``ippc evaluate``'s episodes of the same agent and seeds, and the server's time per
turn (from a turn sent to the next turn sent, minus the client's decision time), median over the session's turns.

    .venv/bin/python bench/host_roundtrip.py [--instances ippc2011:1] [--rounds 3] [--agent random] [--lookahead K]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from client.rddlsim import players
from client.rddlsim.bridge import play_session
from client.rddlsim.host import HostServer
from client.rddlsim.host_store import HostStore
from client.rddlsim.hosted import host_instance
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import parse_instance_spec
from client.results.runners import InProcessRunner
from client.results.runs import run_specs
from client.results.store import Store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", default="ippc2011:1")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--agent", default="random")
    parser.add_argument("--lookahead", type=int, default=None)
    args = parser.parse_args()
    refs = parse_instance_spec(args.instances)
    options = {} if args.lookahead is None else {"lookahead": args.lookahead}
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.sqlite"
        host = HostStore(db, 0, "bench")
        instances = {r.source: host_instance(r) for r in refs}
        with host.open() as store:
            for hosted in instances.values():
                store.ensure_instance(hosted.record)
        server = HostServer(("127.0.0.1", 0), instances, host, args.rounds, 1e6).start()
        rows = []
        try:
            for ref in refs:
                mdp = instances[ref.source].mdp
                marks: list[float] = []
                decided: list[float] = []
                player = players.local_player(mdp, args.agent, options,
                                              round_seed=players.round_seeds(0, ref.source))
                decide = player.decide

                def timed(state: dict[str, bool], steps_left: int, time_left: float | None,
                          decide=decide, marks=marks, decided=decided) -> dict[str, bool]:  # noqa: ANN001
                    marks.append(time.perf_counter())
                    answer = decide(state, steps_left, time_left)
                    decided.append(time.perf_counter() - marks[-1])
                    return answer

                player.decide = timed
                result = play_session(server.address, ref.source, lambda info, p=player: p,
                                      client_name=f"bench-{args.agent}")
                gaps = [b - a - d for a, b, d in zip(marks, marks[1:], decided, strict=False)]
                rows.append((ref.source, result, statistics.median(gaps) * 1e6))
        finally:
            server.close()
            host.close()
        with Store(db) as store:
            (run,) = store.runs()
            specs = run_specs([args.agent], [args.lookahead] if args.lookahead else [])
            jobs, summary = plan_jobs(store, specs, refs, args.rounds, 0, "local")
            evaluate(store, InProcessRunner("bench"), jobs, summary, progress=False)
            print(f"{'instance':30} {'client':>10} {'server':>10} {'store':>10} {'evaluate':>10} {'identical':>9} "
                  f"{'us/turn':>8}")
            for name, result, micros in rows:
                hosted = store.episodes(run_id=run.id, instance=name)
                evaluated = store.episodes(run_id=summary.run_ids[0], instance=name)
                same = all(h.total == e.total and [s.action for s in store.steps(h.id)]
                           == [s.action for s in store.steps(e.id)] for h, e in zip(hosted, evaluated, strict=True))
                print(f"{name:30} {result.round_total:10g} {result.total_reward:10g} "
                      f"{sum(h.total or 0.0 for h in hosted):10g} {sum(e.total or 0.0 for e in evaluated):10g} "
                      f"{'yes' if same else 'NO':>9} {micros:8.0f}")


if __name__ == "__main__":
    main()
