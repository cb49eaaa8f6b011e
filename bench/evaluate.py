"""Evaluation overheads: episodes per second of noop through each runner, the store's per-episode write, replay.

    .venv/bin/python bench/evaluate.py [--instance crossing_traffic_inst_mdp__10] [--episodes 60] [--repeats 3]

noop plans in microseconds, so what is measured is the machinery: the simulator loop, the SQLite transaction per
episode (40 steps), the process pool, the Zenoh round trip per decision (a daemon started for the evaluation; its
start-up time is reported separately and excluded), and replay --verify. Medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from client.daemon.local import LocalDaemon  # noqa: E402
from client.results.evaluate import evaluate, plan_jobs  # noqa: E402
from client.results.instances import InstanceRef, load_mdp  # noqa: E402
from client.results.replay import first_difference  # noqa: E402
from client.results.runners import DaemonRunner, InProcessRunner, ProcessPoolRunner  # noqa: E402
from client.results.runs import code_version, run_specs  # noqa: E402
from client.results.store import Store  # noqa: E402


def timed_evaluation(runner: object, ref: InstanceRef, episodes: int, db: Path) -> float:
    """Seconds to play and store ``episodes`` noop episodes with ``runner`` into a fresh store."""
    with Store(db) as store:
        jobs, summary = plan_jobs(store, run_specs(["noop"], []), [ref], episodes, 0, "bench", mdp_dir=db.parent)
        start = time.perf_counter()
        evaluate(store, runner, jobs, summary, progress=False)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="crossing_traffic_inst_mdp__10")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    ref = InstanceRef(args.instance)
    mdp = load_mdp(ref)
    version = code_version()
    print(f"{args.instance}: {mdp.n_states} state fluents, {mdp.n_actions} actions, horizon {mdp.horizon}; "
          f"{args.episodes} noop episodes per measurement, median of {args.repeats}")
    results: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        def measure(label: str, runner: object) -> None:
            for r in range(args.repeats):
                db = Path(tmp) / f"{label.replace(' ', '_')}-{r}.sqlite"
                results.setdefault(label, []).append(timed_evaluation(runner, ref, args.episodes, db))

        measure("in-process", InProcessRunner(version))
        measure("process pool x2", ProcessPoolRunner(version, 2))
        start = time.perf_counter()
        with LocalDaemon(["--workers", "2"], timeout=90.0) as daemon:
            startup = time.perf_counter() - start
            measure("daemon x2", DaemonRunner(version, daemon.endpoint, 2))
        with Store(Path(tmp) / "in-process-0.sqlite") as store:
            episodes = store.episodes()
            start = time.perf_counter()
            assert all(first_difference(mdp, e, store.steps(e.id)) is None for e in episodes)
            verify = (time.perf_counter() - start) / len(episodes)
    for label, seconds in results.items():
        median = statistics.median(seconds)
        print(f"{label:16s} {args.episodes / median:8.1f} episodes/s  {median / args.episodes * 1000:8.2f} ms/episode"
              f"  {median / args.episodes / mdp.horizon * 1e6:8.1f} us/decision")
    print(f"daemon start-up  {startup:8.2f} s (excluded above)")
    print(f"replay --verify  {verify * 1000:8.2f} ms/episode")


if __name__ == "__main__":
    main()
