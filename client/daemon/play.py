"""Play episodes against a planner daemon: the simulator runs here, the daemon chooses the actions.

Each step's state goes to the daemon through a ``PlannerSession``; the returned flat action index drives the local
``planner.simulator.Simulator``. Episode ``e`` uses simulator seed ``seed + e`` and the agent is reset with that
seed, exactly as ``planner.simulator.run_episode`` does in-process, so a daemon episode equals the in-process one.

If the daemon dies mid-episode and ``reconnect_seconds > 0``, the client keeps its state, waits up to that long
for a daemon (the same one restarted, or another), opens a new session, resets its agent with the episode seed
at the current step, and continues the episode from there.

A decision the agent failed (``DecisionFailed``: it raised, or its worker died) fails its episode: the episode is
reported as failed with the error and has no return, the other episodes go on. A decision the daemon answered with
noop because the planner overran its deadline is played and counted (``PlayedEpisode.fallbacks``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from client.daemon.session import DecisionFailed, PlannerSession, PlannerUnavailable
from client.stats import mean_se
from planner.errors import UsageError
from planner.mdp import FactoredMDP
from planner.simulator import Episode, Simulator


@dataclass(frozen=True)
class PlayedEpisode:
    """One episode played through the daemon; ``reconnects`` counts the sessions reopened mid-episode, ``fallbacks``
    the decisions answered with noop after a deadline overrun. A failed episode has the ``error`` of the decision
    that failed and ``episode`` holds the steps played before it."""

    episode: Episode
    planners: tuple[str, ...]
    reconnects: int
    fallbacks: int
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.error is not None


@dataclass
class PlayReport:
    """The episodes of one ``play`` call, with mean ± standard error of the returns."""

    instance: str
    agent: str
    episodes: list[PlayedEpisode] = field(default_factory=list)

    @property
    def returns(self) -> np.ndarray:
        """The returns of the episodes that did not fail."""
        return np.array([e.episode.total for e in self.episodes if not e.failed])

    @property
    def failed(self) -> list[PlayedEpisode]:
        return [e for e in self.episodes if e.failed]

    def mean_se(self) -> tuple[float, float]:
        """Mean return of the episodes that did not fail and its standard error (0 with one episode; NaN without
        any)."""
        if not len(self.returns):
            return math.nan, math.nan
        mean, se = mean_se(self.returns.tolist())
        return mean, 0.0 if math.isnan(se) else se


class _Planner:
    """The live session of one ``play`` call, reopened when the daemon goes away (if allowed)."""

    def __init__(self, factory: Callable[[], PlannerSession], reconnect_seconds: float) -> None:
        self._factory = factory
        self._reconnect_seconds = reconnect_seconds
        self.session = factory()

    def reopen(self, error: PlannerUnavailable) -> None:
        """Replace the dead session by a new one within ``reconnect_seconds``, or re-raise ``error``."""
        self.session.close()
        end = time.monotonic() + self._reconnect_seconds
        while True:
            try:
                self.session = self._factory()
                return
            except PlannerUnavailable as again:
                if time.monotonic() >= end:
                    raise PlannerUnavailable(f"{error}; no planner came back within {self._reconnect_seconds:g} s "
                                             f"({again})") from None
                time.sleep(0.2)

    def close(self) -> None:
        self.session.close()


def play_episode(planner: _Planner, mdp: FactoredMDP, seed: int, max_reconnects: int) -> PlayedEpisode:
    """One episode of ``mdp`` on simulator seed ``seed`` with the daemon choosing every action."""
    sim = Simulator(mdp, seed)
    state = sim.reset()
    states, actions, rewards, seconds = [state], [], [], []
    planners, reconnects, fallbacks = [planner.session.planner_id], 0, 0
    t, needs_reset, error = 0, True, None
    while t < mdp.horizon:
        try:
            if needs_reset:
                planner.session.start_episode(seed, step=t)
                needs_reset = False
            reply = planner.session.act(t, state, mdp.horizon - t)
        except DecisionFailed as exc:
            error = f"step {t}: {exc}"
            break
        except PlannerUnavailable as exc:
            if reconnects >= max_reconnects:
                raise
            planner.reopen(exc)
            planners.append(planner.session.planner_id)
            reconnects += 1
            needs_reset = True
            continue
        row = mdp.actions[reply.action_index]
        if reply.action != dict(zip(mdp.action_fluents, map(bool, row), strict=True)):
            raise PlannerUnavailable(f"planner {planner.session.planner_id} sent an action mapping that does not "
                                     f"match its action index {reply.action_index}; wrong instance?")
        fallbacks += "fallback" in reply.diagnostics
        seconds.append(reply.decision_seconds)
        state, reward = sim.step(state, reply.action_index, t)
        states.append(state)
        actions.append(reply.action_index)
        rewards.append(reward)
        t += 1
    episode = Episode(seed=int(seed), states=np.array(states), actions=np.array(actions, dtype=np.int64),
                      rewards=np.array(rewards, dtype=np.float64), decision_seconds=np.array(seconds))
    return PlayedEpisode(episode, tuple(planners), reconnects, fallbacks, error)


def play(mdp: FactoredMDP, *, episodes: int, seed: int, endpoint: str, agent: str | None = None,
         options: dict[str, Any] | None = None, instance: str | None = None, rddl: tuple[str, str] | None = None,
         planner_id: str | None = None, timeout: float = 30.0, zenoh_config: str | None = None,
         reconnect_seconds: float = 0.0, max_reconnects: int = 3, step_seconds: float | None = None,
         on_episode: Callable[[int, PlayedEpisode], None] | None = None) -> PlayReport:
    """Play ``episodes`` episodes of ``mdp`` (served by the daemon as ``instance``, default ``mdp.name``; or compiled
    by the daemon from ``rddl``, the texts of the domain and the instance file)."""
    if episodes < 1:
        raise UsageError(f"episodes must be >= 1, got {episodes}")
    if seed < 0:
        raise UsageError(f"seed must be >= 0, got {seed}")
    name = instance or mdp.name

    def factory() -> PlannerSession:
        texts = rddl or (None, None)
        return PlannerSession(endpoint=endpoint, instance=None if rddl else name, domain_text=texts[0],
                              instance_text=texts[1], agent=agent, options=options, planner_id=planner_id,
                              timeout=timeout, zenoh_config=zenoh_config, step_seconds=step_seconds,
                              client_name="ippc play")

    planner = _Planner(factory, reconnect_seconds)
    try:
        if planner.session.state_names != mdp.state_names or planner.session.action_fluents != mdp.action_fluents:
            raise UsageError(f"the daemon's {name} has other fluents than the local one "
                             f"({len(planner.session.state_names)} vs {mdp.n_states} state fluents)")
        report = PlayReport(name, planner.session.agent)
        for e in range(episodes):
            played = play_episode(planner, mdp, seed + e, max_reconnects if reconnect_seconds > 0 else 0)
            report.episodes.append(played)
            if on_episode is not None:
                on_episode(e, played)
        return report
    finally:
        planner.close()
