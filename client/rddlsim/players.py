"""Players for the competition bridge: noop, an in-process agent, and an agent on the planner daemon.

Each factory returns a ``client.rddlsim.Player`` whose ``decide(state, steps_left, time_left)`` maps the state
fluents to the true action fluents. The per-decision budget from the server's ``time-left`` (the whole session's
time, in rddlsim) is the time left shared evenly over the decisions still to play in the session, unless an
explicit ``step_seconds`` is given (see ``_Budget``).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from client.rddlsim.bridge import Player, SessionInfo
from client.rddlsim.protocol import TaskText
from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP


def noop_player(info: SessionInfo | None = None) -> Player:
    """Always sends the noop (no true action fluent); needs no compiled task."""
    return Player(decide=lambda state, steps_left, time_left: {})


def resolve_task(info: SessionInfo) -> TaskText:
    """The task text: from ``session-init``, or the shipped instance of that name (the 2011 server sent none)."""
    if info.task is not None:
        return info.task
    from planner.rddl import catalog

    files = catalog.find(info.instance)
    return TaskText(files.domain_path.read_text(encoding="utf-8"), files.instance_path.read_text(encoding="utf-8"))


def compile_task(info: SessionInfo) -> FactoredMDP:
    """Compile the session's task into a FactoredMDP (the shipped instance when the server sent no task)."""
    from planner.rddl import catalog, compile_text

    if info.task is None:
        return catalog.load(info.instance)
    return compile_text(info.task.domain_text, info.task.instance_text, source=f"session-init of {info.instance}")


class _Budget:
    """Planning time from the server's ``time-left``, which in rddlsim covers every decision left in the session.

    ``round_share`` is the part of it for the ``steps_left`` decisions left in this round (the session time shared
    evenly over the decisions left in the session); ``seconds`` is one decision's part, or ``step_seconds`` if fixed.
    """

    def __init__(self, horizon: int, step_seconds: float | None) -> None:
        self.horizon = horizon
        self.step_seconds = step_seconds
        self.rounds_after = 0

    def round_share(self, steps_left: int, time_left: float | None) -> float | None:
        if time_left is None:
            return None
        return max(0.0, time_left) * steps_left / (steps_left + self.rounds_after * self.horizon)

    def seconds(self, steps_left: int, time_left: float | None) -> float | None:
        if self.step_seconds is not None:
            return self.step_seconds
        share = self.round_share(steps_left, time_left)
        return None if share is None else share / steps_left


def local_player(mdp: FactoredMDP, agent: str, options: dict[str, Any] | None = None, *, seed: int = 0,
                 step_seconds: float | None = None) -> Player:
    """An agent from ``planner.agents.build_agent`` run in this process on ``mdp``.

    Before round ``r`` the agent is reset with seed ``seed + r``. States are converted with ``mdp.state_names``
    (booleans, 0 = false) and flat action ``k`` becomes ``{fluent: mdp.actions[k, j]}``.
    """
    from planner.agents import build_agent

    if np.any(mdp.cardinality != 2):
        raise UsageError(f"{mdp.name} has multi-valued state variables; the competition bridge plays boolean tasks")
    built = build_agent(agent, mdp, **(options or {}))
    budget = _Budget(mdp.horizon, step_seconds)

    def start_round(round_num: int, rounds_left: int) -> None:
        built.reset(seed + round_num)
        budget.rounds_after = rounds_left

    def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        vector = np.fromiter((state[name] for name in mdp.state_names), dtype=np.int64, count=mdp.n_states)
        seconds = budget.seconds(steps_left, time_left)
        index = built.act(vector, min(steps_left, mdp.horizon), None if seconds is None else time.monotonic() + seconds)
        return {name: bool(v) for name, v in zip(mdp.action_fluents, mdp.actions[index], strict=True)}

    return Player(decide=decide, horizon=mdp.horizon, state_fluents=frozenset(mdp.state_names),
                  action_fluents=frozenset(mdp.action_fluents), max_nondef_actions=mdp.max_nondef_actions,
                  start_round=start_round)


def daemon_player(info: SessionInfo, *, endpoint: str, agent: str | None, options: dict[str, Any] | None = None,
                  seed: int = 0, step_seconds: float | None = None, client_name: str | None = None,
                  timeout: float = 30.0) -> Player:
    """An agent on the planner daemon behind ``endpoint`` (``client.daemon.session.PlannerSession``).

    The daemon compiles the session's task text; before round ``r`` the episode is started with seed ``seed + r``.
    The daemon reads ``time_left`` as the seconds for the decisions left in the episode, so it is sent this round's
    share of the session time.
    """
    from client.daemon.session import PlannerSession

    task = resolve_task(info)
    session = PlannerSession(endpoint=endpoint, domain_text=task.domain_text, instance_text=task.instance_text,
                             agent=agent, options=dict(options or {}), step_seconds=step_seconds,
                             client_name=client_name, timeout=timeout)
    step = [0]
    budget = _Budget(session.horizon, None)

    def start_round(round_num: int, rounds_left: int) -> None:
        session.start_episode(seed + round_num)
        step[0] = 0
        budget.rounds_after = rounds_left

    def decide(state: dict[str, bool], steps_left: int, time_left: float | None) -> dict[str, bool]:
        share = budget.round_share(steps_left, time_left)
        reply = session.act(step[0], state, min(steps_left, session.horizon), share)
        step[0] += 1
        return {name: bool(value) for name, value in reply.action.items()}

    return Player(decide=decide, horizon=session.horizon, state_fluents=frozenset(session.state_names),
                  action_fluents=frozenset(session.action_fluents), start_round=start_round, close=session.close)
