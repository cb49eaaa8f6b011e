"""Agents that misbehave on purpose, loaded into the daemon's workers through the ``agents`` setting."""

from __future__ import annotations

import time

import numpy as np

from planner.agents.base import SEED_OPTION, Agent, Diagnostics, Option


class SleepyAgent(Agent):
    """Sleeps ``sleep`` seconds per decision, ignoring any deadline, then plays action 1 (a planner that overruns)."""

    name = "sleepy"
    options = (SEED_OPTION, Option("sleep", float, 1.0, "seconds to sleep per decision", minimum=0.0))

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        time.sleep(self.config["sleep"])
        return Diagnostics(action=1, value=1.5, iterations=7)


class FailingAgent(Agent):
    """Raises on every decision whose steps_left is a multiple of ``every`` and plays action 1 otherwise."""

    name = "failing"
    options = (SEED_OPTION, Option("every", int, 2, "fail when steps_left % every == 0", minimum=1))

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        if steps_left % self.config["every"] == 0:
            raise ZeroDivisionError("planned badly on purpose")
        return Diagnostics(action=1)


class DeadlineAgent(Agent):
    """Reports the seconds left until its deadline (or -1 without one) as its value; plays noop."""

    name = "deadline"

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        return Diagnostics(action=0, value=-1.0 if deadline is None else deadline - time.monotonic())


class CrashAgent(Agent):
    """Kills its own worker process on the first decision (a segfaulting planner)."""

    name = "crash"

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        import os

        os._exit(3)


AGENTS = {
    "sleepy": "tests.server.fake_agents:SleepyAgent",
    "failing": "tests.server.fake_agents:FailingAgent",
    "deadline": "tests.server.fake_agents:DeadlineAgent",
    "crash": "tests.server.fake_agents:CrashAgent",
}
