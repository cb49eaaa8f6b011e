"""Episode runners for ``ippc evaluate``: in-process, a spawn-started process pool, and planner daemons over Zenoh.

Every runner takes ``EpisodeJob``s and yields ``EpisodeRecord``s as episodes finish; the simulator always runs on
the client side (``client.results.episodes.play_episode``), only the decisions differ. Each episode gets a freshly built
agent, so its result cannot depend on which episodes a worker played before.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

from client.results.episodes import AgentDecider, Decision, EpisodeJob, RunnerUnavailable, failed_record, play_episode
from client.results.instances import InstanceRef, load_mdp
from client.results.store import EpisodeRecord
from planner.errors import UsageError
from server.process import exit_with_parent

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
    try:
        agent = build_agent(job.agent, mdp, **job.options)
    except Exception as exc:  # noqa: BLE001 - e.g. an agent that refuses the instance: recorded, evaluation goes on
        return failed_record(job, f"building the agent: {type(exc).__name__}: {exc}", version)
    return play_episode(mdp, AgentDecider(agent), job, version)


class InProcessRunner:
    """Plays episodes one after the other in this process."""

    transport = "local"

    def __init__(self, version: str) -> None:
        self.version = version

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]:
        for job in jobs:
            yield play_local_job(job, self.version)


def completed_in_turn(submit: Callable[[EpisodeJob], cf.Future[EpisodeRecord]], jobs: Iterable[EpisodeJob],
                      limit: int) -> Iterator[EpisodeRecord]:
    """Submit ``jobs`` with at most ``limit`` in flight and yield each record as it completes.

    Closing the generator (an interrupted evaluation) cancels the submitted jobs that have not started.
    """
    pending = iter(jobs)
    in_flight: set[cf.Future[EpisodeRecord]] = set()
    try:
        while True:
            while len(in_flight) < limit:
                job = next(pending, None)
                if job is None:
                    break
                in_flight.add(submit(job))
            if not in_flight:
                return
            done, in_flight = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
            for future in done:
                yield future.result()
    finally:
        for future in in_flight:
            future.cancel()


class ProcessPoolRunner:
    """Plays episodes in ``workers`` spawn-started processes, at most ``2 * workers`` episodes in flight.

    Spawn, not fork: forking after zenoh (or any thread pool) is opened hangs the child.
    """

    transport = "local"

    def __init__(self, version: str, workers: int) -> None:
        if workers < 1:
            raise UsageError(f"--workers must be at least 1, got {workers}")
        self.version = version
        self.workers = workers

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]:
        context = multiprocessing.get_context("spawn")
        executor = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=context,
                                          initializer=exit_with_parent)
        try:
            yield from completed_in_turn(lambda job: executor.submit(play_local_job, job, self.version), jobs,
                                         2 * self.workers)
        finally:
            executor.shutdown(wait=True, cancel_futures=True)


# ------------------------------------------------------------------------------------------------ daemons
class SessionDecider:
    """A planning session on a daemon. A planner that raised there (``DecisionFailed``) fails the episode, as it would
    in-process; an overrun noop (``diagnostics["fallback"]``) is kept and recorded with the step. A daemon that is
    busy (a quota used up, shutting down) is not the agent's fault: ``RunnerUnavailable``, the episode is retried."""

    def __init__(self, session: Any) -> None:
        self.session = session

    def start_episode(self, seed: int) -> None:
        with _busy_is_unavailable():
            self.session.start_episode(seed)

    def decide(self, t: int, state: np.ndarray, steps_left: int, step_seconds: float | None) -> Decision:
        with _busy_is_unavailable():
            reply = self.session.act(t, state, steps_left)
        diagnostics = {k: v for k, v in reply.diagnostics.items() if k not in ("action", "seconds")}
        return Decision(int(reply.action_index), float(reply.decision_seconds), diagnostics)


@contextlib.contextmanager
def _busy_is_unavailable() -> Iterator[None]:
    """A daemon answering ``busy`` (``PlannerError.reason``) becomes ``RunnerUnavailable``."""
    from client.daemon.session import PlannerError

    try:
        yield
    except PlannerError as exc:
        if exc.reason == "busy":
            raise RunnerUnavailable(str(exc)) from None
        raise


def play_daemon_job(job: EpisodeJob, version: str, endpoint: str, timeout: float,
                    zenoh_config: str | None = None) -> EpisodeRecord:
    """Play one job through a fresh planning session (the least loaded daemon behind ``endpoint``)."""
    from client.daemon.session import PlannerError, PlannerSession, PlannerUnavailable
    from planner.rddl import read_rddl

    mdp = cached_mdp(job.source)
    texts = (read_rddl(job.rddl[0]), read_rddl(job.rddl[1])) if job.rddl is not None else (None, None)
    try:
        session = PlannerSession(endpoint=endpoint, instance=None if job.rddl else job.instance,
                                 domain_text=texts[0], instance_text=texts[1], agent=job.agent, options=job.options,
                                 timeout=timeout, zenoh_config=zenoh_config, step_seconds=job.step_seconds,
                                 client_name="ippc-evaluate")
    except PlannerUnavailable as exc:
        raise RunnerUnavailable(str(exc)) from None
    except PlannerError as exc:  # e.g. an agent that refuses the instance: recorded, the evaluation goes on
        if exc.reason == "busy":
            raise RunnerUnavailable(str(exc)) from None
        return failed_record(job, f"opening the session: {exc}", version)
    try:
        if session.state_names != mdp.state_names or session.horizon != mdp.horizon:
            raise UsageError(f"planner {session.planner_id} compiled {job.instance} differently from this client "
                             "(other state fluents or horizon); run both from the same code version")
        try:
            return play_episode(mdp, SessionDecider(session), job, version)
        except PlannerUnavailable as exc:
            raise RunnerUnavailable(str(exc)) from None
    finally:
        session.close()


class DaemonRunner:
    """Plays episodes through planner daemons over Zenoh, ``workers`` episodes at a time (client threads; the
    simulator runs here, the planning on the daemons)."""

    def __init__(self, version: str, endpoint: str, workers: int, timeout: float = 120.0,
                 zenoh_config: str | None = None) -> None:
        if workers < 1:
            raise UsageError(f"--workers must be at least 1, got {workers}")
        self.version, self.endpoint, self.workers = version, endpoint, workers
        self.timeout, self.zenoh_config = timeout, zenoh_config
        self.transport = f"zenoh {endpoint}"

    def check(self) -> list[str]:
        """The planner ids alive behind the endpoint; ``RunnerUnavailable`` when there are none."""
        from client.daemon.session import PlannerUnavailable, discover_planners

        try:
            ids = discover_planners(self.endpoint, timeout=min(self.timeout, 5.0), zenoh_config=self.zenoh_config)
        except PlannerUnavailable as exc:
            raise RunnerUnavailable(str(exc)) from None
        if not ids:
            raise RunnerUnavailable(f"no planner daemon is alive behind {self.endpoint}; start one with "
                                    "'ippc serve' or evaluate with --local")
        return ids

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]:
        with cf.ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="ippc-eval") as executor:
            yield from completed_in_turn(
                lambda job: executor.submit(play_daemon_job, job, self.version, self.endpoint, self.timeout,
                                            self.zenoh_config), jobs, self.workers)
