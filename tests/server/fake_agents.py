"""Agents that misbehave on purpose, loaded into the daemon's workers through the ``agents`` setting."""

from __future__ import annotations

import time
from typing import Any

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


class ScheduledDeadlineAgent(DeadlineAgent):
    """A deadline agent with the linear schedule of its MDP's horizon (``Agent.schedule_weights``)."""

    name = "scheduled"

    def schedule_weights(self) -> np.ndarray:
        from planner.agents.schedule import linear_weights

        return linear_weights(self.mdp.horizon)


class CrashAgent(Agent):
    """Kills its own worker process on the first decision (a segfaulting planner)."""

    name = "crash"

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        import os

        os._exit(3)


class SlowBuildAgent(Agent):
    """Takes ``build`` seconds to build (an agent that precomputes), then plays noop."""

    name = "slowbuild"
    options = (SEED_OPTION, Option("build", float, 1.0, "seconds to build", minimum=0.0))

    def __init__(self, mdp: Any, **options: Any) -> None:
        super().__init__(mdp, **options)
        time.sleep(self.config["build"])

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        return Diagnostics(action=0)


class BlockingAgent(Agent):
    """On each decision connects to the test's socket on 127.0.0.1:``port``, says ``started`` and blocks until the test
    closes the connection; then plays action 1. The test knows exactly when a decision is in progress."""

    name = "blocking"
    options = (SEED_OPTION, Option("port", int, 0, "the test's listening port", minimum=1))

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        import socket

        with socket.create_connection(("127.0.0.1", self.config["port"]), timeout=120) as conn:
            conn.sendall(b"started")
            while conn.recv(16):
                pass
        return Diagnostics(action=1)


class StateHashAgent(Agent):
    """Plays the legal action numbered ``sum_i (i + 1) * state[i]`` modulo the number of legal actions: a pure
    function of every state variable's value, so a client that sends a wrong value gets other actions."""

    name = "statehash"

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        legal = np.flatnonzero(self.legal_now) if self.legal_now is not None else np.arange(self.mdp.n_actions)
        key = int(np.dot(np.arange(1, state.size + 1), state))
        return Diagnostics(action=int(legal[key % legal.size]))


def thread_sched(pid: int, tid: int) -> tuple[int, int]:
    """The niceness and the scheduling policy (``os.SCHED_*``) of thread ``tid`` of process ``pid``, from its
    ``/proc`` stat (fields 19 and 41)."""
    with open(f"/proc/{pid}/task/{tid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()          # fields[0] is field 3, the state
    return int(fields[16]), int(fields[38])


class BurnAgent(Agent):
    """Burns ``build`` CPU seconds while it is built and up to ``burn`` CPU seconds per decision, stopping early once
    its thread has the ``SCHED_IDLE`` policy (the worker demoted it), then plays noop; reports its process and thread
    ids and its thread's niceness and policy before and after."""

    name = "burn"
    options = (SEED_OPTION, Option("burn", float, 0.0, "CPU seconds to burn at most", minimum=0.0),
               Option("build", float, 0.0, "CPU seconds to burn while the agent is built", minimum=0.0))

    def __init__(self, mdp: Any, **options: Any) -> None:
        super().__init__(mdp, **options)
        start = time.thread_time()
        while time.thread_time() - start < self.config["build"]:
            pass

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        import os
        import threading

        pid, tid = os.getpid(), threading.get_native_id()
        before = after = thread_sched(pid, tid)
        start = time.thread_time()
        while time.thread_time() - start < self.config["burn"] and after[1] != os.SCHED_IDLE:
            after = thread_sched(pid, tid)
        return Diagnostics(action=0, extra={"pid": pid, "tid": tid, "niceness_before": before[0],
                                            "policy_before": before[1], "niceness_after": after[0],
                                            "policy_after": after[1]})


AGENTS = {
    "sleepy": "tests.server.fake_agents:SleepyAgent",
    "failing": "tests.server.fake_agents:FailingAgent",
    "deadline": "tests.server.fake_agents:DeadlineAgent",
    "scheduled": "tests.server.fake_agents:ScheduledDeadlineAgent",
    "crash": "tests.server.fake_agents:CrashAgent",
    "slowbuild": "tests.server.fake_agents:SlowBuildAgent",
    "blocking": "tests.server.fake_agents:BlockingAgent",
    "statehash": "tests.server.fake_agents:StateHashAgent",
    "burn": "tests.server.fake_agents:BurnAgent",
}


class Gate:
    """The test's side of ``BlockingAgent``: ``wait_started`` returns once a decision connected (a bounded wait on
    the socket, no sleeping); ``release`` lets every connected decision finish."""

    def __init__(self) -> None:
        import socket

        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._server.getsockname()[1])
        self._held: list[Any] = []

    def wait_started(self, timeout: float = 60.0) -> None:
        self._server.settimeout(timeout)
        conn, _ = self._server.accept()
        conn.settimeout(timeout)
        assert conn.recv(7) == b"started"
        self._held.append(conn)

    def release(self) -> None:
        for conn in self._held:
            conn.close()
        self._held.clear()

    def close(self) -> None:
        self.release()
        self._server.close()
