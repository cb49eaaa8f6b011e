"""One episode of an evaluation: the job (picklable, for spawn workers), the decider that plays the agent's side (an
in-process agent or a daemon session), and ``play_episode``, which simulates it here and returns its record."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from client.results.store import EpisodeRecord, StepRecord
from planner.errors import IPPCError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP


class RunnerUnavailable(IPPCError, RuntimeError):
    """The episode could not be played for a reason outside the agent (a daemon died): not stored, retried later."""


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to play (picklable: it crosses to spawn-started workers); ``source`` is where its MDP loads from
    (a shipped name or a ``.npz`` file), ``instance`` the name it is stored under (and asked of a daemon), ``rddl``
    the domain and instance file of an instance given as RDDL (a daemon compiles their texts)."""

    run_id: int
    agent: str
    options: dict[str, Any]
    source: str
    instance: str
    index: int
    seed: int
    step_seconds: float | None = None
    rddl: tuple[str, str] | None = None


@dataclass(frozen=True)
class Decision:
    action: int
    seconds: float
    diagnostics: dict[str, Any] = field(default_factory=dict)


class Decider(Protocol):
    """What plays the agent's side of an episode: an in-process agent or a planner daemon session."""

    def start_episode(self, seed: int) -> None: ...

    def decide(self, t: int, state: np.ndarray, steps_left: int, step_seconds: float | None) -> Decision: ...


class AgentDecider:
    """An in-process ``planner.agents`` agent."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent

    def start_episode(self, seed: int) -> None:
        self.agent.reset(seed)

    def decide(self, t: int, state: np.ndarray, steps_left: int, step_seconds: float | None) -> Decision:
        deadline = None if step_seconds is None else time.monotonic() + step_seconds
        start = time.perf_counter()
        action = self.agent.act(state, steps_left, deadline)
        seconds = time.perf_counter() - start
        diagnostics = {k: v for k, v in self.agent.last.as_dict().items() if k not in ("action", "seconds")}
        return Decision(int(action), seconds, diagnostics)


def episode_return(rewards: Iterable[float]) -> float:
    """The return of an episode: the plain float64 sum of its rewards (what replay recomputes)."""
    return float(np.sum(np.asarray(list(rewards), dtype=np.float64)))


def failed_record(job: EpisodeJob, error: str, version: str, wall_seconds: float = 0.0,
                  steps: tuple[StepRecord, ...] = ()) -> EpisodeRecord:
    """The record of an episode that failed with ``error`` after ``steps``."""
    return EpisodeRecord(job.run_id, job.instance, job.index, job.seed, "failed", None, wall_seconds, steps, None,
                         error, version)


def play_episode(mdp: FactoredMDP, decider: Decider, job: EpisodeJob, version: str) -> EpisodeRecord:
    """Play one episode with the local simulator; an exception of the agent gives a ``failed`` record.

    ``RunnerUnavailable`` propagates (the episode is not the agent's fault and must be retried).
    """
    from planner.simulator import Simulator

    start = time.perf_counter()
    sim = Simulator(mdp, job.seed)
    state = sim.reset()
    steps: list[StepRecord] = []
    try:
        decider.start_episode(job.seed)
        for t in range(mdp.horizon):
            decision = decider.decide(t, state, mdp.horizon - t, job.step_seconds)
            nxt, reward = sim.step(state, decision.action, t)
            steps.append(StepRecord(t, state, decision.action, reward, decision.seconds, decision.diagnostics))
            state = nxt
    except RunnerUnavailable:
        raise
    except Exception as exc:  # noqa: BLE001 - any agent failure is recorded, and the evaluation goes on
        return failed_record(job, f"step {len(steps)}: {type(exc).__name__}: {exc}", version,
                             time.perf_counter() - start, tuple(steps))
    return EpisodeRecord(job.run_id, job.instance, job.index, job.seed, "ok",
                         episode_return(s.reward for s in steps), time.perf_counter() - start, tuple(steps), state,
                         None, version)


class EpisodeRunner(Protocol):
    """Plays jobs and yields their records as they finish (in any order)."""

    transport: str

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]: ...
