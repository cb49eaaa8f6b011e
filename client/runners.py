"""Episode runners for ``ippc evaluate``: in-process, a spawn-started process pool, and planner daemons over Zenoh.

Every runner takes ``EpisodeJob``s and yields ``EpisodeRecord``s as episodes finish; the simulator always runs on
the client side (``client.evaluate.play_episode``), only the decisions differ. Each episode gets a freshly built
agent, so its result cannot depend on which episodes a worker played before.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import threading
from collections.abc import Iterator
from typing import TYPE_CHECKING

from client.evaluate import AgentDecider, EpisodeJob, InstanceRef, load_mdp, play_episode
from client.store import EpisodeRecord

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP

_MDP_CACHE: dict[str, FactoredMDP] = {}
_MDP_CACHE_SIZE = 4


def cached_mdp(source: str) -> FactoredMDP:
    """The MDP of ``source``, compiled once per process (the few most recent instances are kept)."""
    if source not in _MDP_CACHE:
        if len(_MDP_CACHE) >= _MDP_CACHE_SIZE:
            _MDP_CACHE.pop(next(iter(_MDP_CACHE)))
        _MDP_CACHE[source] = load_mdp(InstanceRef(source))
    return _MDP_CACHE[source]


def play_local_job(job: EpisodeJob, version: str) -> EpisodeRecord:
    """Play one job with an in-process agent built for this episode (top level: picklable for spawn workers)."""
    from planner.agents import build_agent

    mdp = cached_mdp(job.source)
    return play_episode(mdp, AgentDecider(build_agent(job.agent, mdp, **job.options)), job, version)


def _exit_with_parent() -> None:
    """Pool worker initializer: exit as soon as the parent process dies (even by SIGKILL).

    A spawn worker holds both ends of the executor's call queue, so it never sees EOF and would otherwise block
    forever as an orphan; ``parent_process().join()`` waits on the parent's sentinel instead.
    """
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=lambda: (parent.join(), os._exit(1)), daemon=True, name="parent-watch").start()


class InProcessRunner:
    """Plays episodes one after the other in this process."""

    transport = "local"

    def __init__(self, version: str) -> None:
        self.version = version

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]:
        for job in jobs:
            yield play_local_job(job, self.version)


class ProcessPoolRunner:
    """Plays episodes in ``workers`` spawn-started processes, at most ``2 * workers`` episodes in flight.

    Spawn, not fork: forking after zenoh (or any thread pool) is opened hangs the child.
    """

    transport = "local"

    def __init__(self, version: str, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"--workers must be at least 1, got {workers}")
        self.version = version
        self.workers = workers

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]:
        context = multiprocessing.get_context("spawn")
        pending = iter(jobs)
        executor = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=context,
                                          initializer=_exit_with_parent)
        try:
            in_flight: set[cf.Future[EpisodeRecord]] = set()
            while True:
                while len(in_flight) < 2 * self.workers:
                    job = next(pending, None)
                    if job is None:
                        break
                    in_flight.add(executor.submit(play_local_job, job, self.version))
                if not in_flight:
                    return
                done, in_flight = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    yield future.result()
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
