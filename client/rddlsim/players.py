"""Players for the competition bridge: noop, an in-process agent, and an agent on the planner daemon.

Each factory returns a ``client.rddlsim.Player`` whose ``decide(state, steps_left, time_left)`` maps the state
fluents to the true action fluents. The per-decision budget from the server's ``time-left`` (the whole session's
time, in rddlsim; or ``session_seconds`` counted here from the connection when the server reports none) is the time
left, minus a safety margin, shared evenly over the decisions still to play in the session, unless an explicit
``step_seconds`` is given (see ``_Budget``). Agents are anytime: a decision returns by its deadline.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from client.rddlsim.bridge import Player, SessionInfo, State
from client.rddlsim.protocol import ProtocolError, TaskText
from planner.agents.schedule import decision_fraction, weights_left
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


# Held back from the session's time left when sharing it over the decisions left: a fraction of it and a constant
# (compiling, the connection, replies in flight), so that decisions that overrun their share a little never make the
# session run out of time.
SAFETY_FRACTION = 0.05
SAFETY_SECONDS = 2.0


class _Budget:
    """Planning time from the session's time left, shared over the decisions left in the session: evenly, or in
    proportion to the agent's schedule ``weights`` (``Agent.schedule_weights``; ``planner.agents.schedule``).

    The time left is the server's ``time-left`` (in rddlsim it covers every decision left in the session) or, when
    the server reports none (pyRDDLGym's server), ``session_seconds`` minus the time since ``started`` (the
    connection, as rddlsim counts it; else when the budget was made). ``round_share`` is the part of it, minus the
    safety margin, for the ``steps_left`` decisions left in this round, the later rounds counted at the length of
    this one (its first decision's ``steps_left``: ``horizon`` on rddlsim, ``horizon - 1`` on pyRDDLGym's server),
    each decision counted at its weight; ``seconds`` is one decision's part (its weight's share of the round's), or
    ``step_seconds`` if fixed. Every budget given and every decision's
    duration are recorded for ``summary`` (the session) and ``round_summary`` (the round played last).
    """

    def __init__(self, horizon: int, step_seconds: float | None, session_seconds: float | None = None,
                 started: float | None = None, weights: Sequence[float] | np.ndarray | None = None) -> None:
        self.horizon = horizon
        self.weights = weights
        self.step_seconds = step_seconds
        self.session_seconds = session_seconds
        self.started = time.monotonic() if started is None else started
        self.rounds_after = 0
        self.round_decisions = horizon
        self.round_budgets: list[float] = []
        self.first_of_round = False                     # the next decision is the first of a round
        self.budgets: list[float] = []
        self.durations: list[float] = []
        self.last_time_left: float | None = None

    def start_round(self, rounds_left: int) -> None:
        """A round starts, with ``rounds_left`` rounds after it."""
        self.rounds_after = rounds_left
        self.round_budgets, self.first_of_round = [], True

    def time_left(self, reported: float | None) -> float | None:
        if reported is None and self.session_seconds is not None:
            reported = self.session_seconds - (time.monotonic() - self.started)
        if reported is not None:
            self.last_time_left = reported
        return reported

    def round_share(self, steps_left: int, time_left: float | None) -> float | None:
        if self.first_of_round:
            self.round_decisions, self.first_of_round = max(1, steps_left), False
        time_left = self.time_left(time_left)
        if time_left is None:
            return None
        usable = max(0.0, time_left * (1.0 - SAFETY_FRACTION) - SAFETY_SECONDS)
        left = weights_left(self.weights, steps_left)
        return usable * left / (left + self.rounds_after * weights_left(self.weights, self.round_decisions))

    def seconds(self, steps_left: int, time_left: float | None) -> float | None:
        share = self.round_share(steps_left, time_left)
        if self.step_seconds is not None:
            return self.step_seconds
        return self.decision_seconds(share, steps_left)

    def decision_seconds(self, share: float | None, steps_left: int) -> float | None:
        """The next decision's part of the round's ``share`` for its ``steps_left`` decisions (its weight's)."""
        return None if share is None else share * decision_fraction(self.weights, steps_left)

    def record(self, budget: float | None, duration: float) -> None:
        if budget is not None:
            self.budgets.append(budget)
            self.round_budgets.append(budget)
        self.durations.append(duration)

    def summary(self) -> str:
        """Per-step budgets, decision times and the time left at the last decision, in one line."""
        def spread(values: list[float]) -> str:
            return f"median {np.median(values):.3f} s (min {min(values):.3f}, max {max(values):.3f})"
        parts = [f"{len(self.durations)} decisions {spread(self.durations)}"] if self.durations else []
        if self.budgets:
            parts.append(f"per-step budget {spread(self.budgets)}")
        if self.last_time_left is not None:
            parts.append(f"time left at the last decision {self.last_time_left:.1f} s")
        return "; ".join(parts)

    def round_summary(self) -> str:
        """The round played last: its median per-step budget and the time left at its last decision."""
        parts = [f"per-step budget median {np.median(self.round_budgets):.3f} s"] if self.round_budgets else []
        if self.last_time_left is not None:
            parts.append(f"time left {self.last_time_left:.1f} s")
        return ", ".join(parts)


def round_seeds(seed: int, instance: str | None = None) -> Callable[[int], int]:
    """The agent's seed before round ``r`` (from 1): ``seed + r``; or, given the ``instance``, ``ippc evaluate``'s
    seed of episode ``r - 1`` under base seed ``seed`` (what ``ippc host`` simulates round ``r`` of a first session
    with, so the agent then plays exactly the episodes ``ippc evaluate`` plays)."""
    if instance is None:
        return lambda round_num: seed + round_num
    from client.results.runs import episode_seed

    return lambda round_num: episode_seed(seed, instance, round_num - 1)


def value_indices(task: str, cardinality: Sequence[int] | np.ndarray,
                  value_names: Sequence[Sequence[str]]) -> list[dict[str, int]]:
    """Per state variable, value name -> index (``{}`` for a boolean); ``UsageError`` for a multi-valued variable
    without value names (the bridge could not read it from a turn)."""
    if any(int(c) != 2 and not names for c, names in zip(cardinality, value_names, strict=True)):
        raise UsageError(f"{task} has multi-valued state variables without value names; the competition bridge "
                         "plays boolean and enum-valued tasks")
    return [{value: k for k, value in enumerate(names)} for names in value_names]


def state_vector(state: State, state_names: Sequence[str], value_index: list[dict[str, int]]) -> np.ndarray:
    """The int array ``(n,)`` of a turn's ``state`` (fluent -> bool, or an enum value's name as rddlsim writes it)
    in ``state_names`` order; ``ProtocolError`` names a fluent that is missing or has a value it cannot take."""
    out = np.empty(len(state_names), dtype=np.int64)
    for i, (name, values) in enumerate(zip(state_names, value_index, strict=True)):
        if name not in state:
            raise ProtocolError(f"the state has no value for state fluent {name}")
        value = state[name]
        if values:
            if not isinstance(value, str) or value not in values:
                raise ProtocolError(f"state fluent {name} has the value {value!r}, not one of {', '.join(values)}")
            out[i] = values[value]
        elif isinstance(value, bool):
            out[i] = int(value)
        else:
            raise ProtocolError(f"state fluent {name} has the value {value!r}; it is a boolean fluent")
    return out


def local_player(mdp: FactoredMDP, agent: str, options: dict[str, Any] | None = None, *, seed: int = 0,
                 step_seconds: float | None = None, session_seconds: float | None = None,
                 round_seed: Callable[[int], int] | None = None, session_start: float | None = None) -> Player:
    """An agent from ``planner.agents.build_agent`` run in this process on ``mdp``.

    ``session_seconds`` counts from ``session_start`` (``time.monotonic()``; the connection, so that compiling the
    task and building the agent are counted as a server counts them; default now). Before round ``r`` the agent is
    reset with seed ``round_seed(r)`` (default ``seed + r``). States are converted
    with ``mdp.state_names`` (booleans, 0 = false; an enum-valued fluent's value name, ``@high``, to its index in
    ``mdp.value_names``) and flat action ``k`` becomes ``{fluent: mdp.actions[k, j]}``.
    """
    from planner.agents import build_agent

    named = mdp.value_names or ((),) * mdp.n_states
    value_index = value_indices(mdp.name, mdp.cardinality, named)
    built = build_agent(agent, mdp, **(options or {}))
    budget = _Budget(mdp.horizon, step_seconds, session_seconds, session_start, built.schedule_weights())
    seed_of = round_seed or round_seeds(seed)

    def start_round(round_num: int, rounds_left: int) -> None:
        built.reset(seed_of(round_num))
        budget.start_round(rounds_left)

    def decide(state: State, steps_left: int, time_left: float | None) -> dict[str, bool]:
        vector = state_vector(state, mdp.state_names, value_index)
        seconds = budget.seconds(steps_left, time_left)
        start = time.monotonic()
        index = built.act(vector, min(steps_left, mdp.horizon), None if seconds is None else start + seconds)
        budget.record(seconds, time.monotonic() - start)
        return {name: bool(v) for name, v in zip(mdp.action_fluents, mdp.actions[index], strict=True)}

    return Player(decide=decide, horizon=mdp.horizon, state_fluents=frozenset(mdp.state_names),
                  action_fluents=frozenset(mdp.action_fluents), max_nondef_actions=mdp.max_nondef_actions,
                  start_round=start_round, summary=budget.summary, round_summary=budget.round_summary,
                  state_values={n: v for n, v in zip(mdp.state_names, named, strict=True) if v})


def daemon_player(info: SessionInfo, *, endpoint: str, agent: str | None, options: dict[str, Any] | None = None,
                  seed: int = 0, step_seconds: float | None = None, client_name: str | None = None,
                  timeout: float = 30.0, session_seconds: float | None = None,
                  round_seed: Callable[[int], int] | None = None) -> Player:
    """An agent on the planner daemon behind ``endpoint`` (``client.daemon.session.PlannerSession``).

    The daemon compiles the session's task text; before round ``r`` the episode is started with seed
    ``round_seed(r)`` (default ``seed + r``). States go to the daemon as one integer per state variable (an
    enum-valued fluent's value name, ``@east``, as its index in the open reply's ``value_names``); a daemon older
    than value names can play boolean tasks only (``PlannerError`` otherwise).
    The daemon reads ``time_left`` as the seconds for the decisions left in the episode, so it is sent this round's
    share of the session time, counted with the agent's schedule as the daemon reports it (``schedule`` of the open
    reply; the daemon gives each decision its weight's share of it).
    """
    from client.daemon.session import PlannerSession

    task = resolve_task(info)
    session = PlannerSession(endpoint=endpoint, domain_text=task.domain_text, instance_text=task.instance_text,
                             agent=agent, options=dict(options or {}), step_seconds=step_seconds,
                             client_name=client_name, timeout=timeout)
    try:
        named = session.value_names
        if named is None:       # a daemon older than value names: right only if every variable is boolean
            named = ((),) * len(session.state_names) if all(int(c) == 2 for c in session.cardinality) \
                else session.require_value_names()
        value_index = value_indices(info.instance, session.cardinality, named)
    except BaseException:
        session.close()
        raise
    step = [0]
    budget = _Budget(session.horizon, None, session_seconds, info.connected_at, session.schedule)
    seed_of = round_seed or round_seeds(seed)

    def start_round(round_num: int, rounds_left: int) -> None:
        session.start_episode(seed_of(round_num))
        step[0] = 0
        budget.start_round(rounds_left)

    def decide(state: State, steps_left: int, time_left: float | None) -> dict[str, bool]:
        share = budget.round_share(steps_left, time_left)
        start = time.monotonic()
        vector = state_vector(state, session.state_names, value_index)
        reply = session.act(step[0], vector, min(steps_left, session.horizon), share)
        budget.record(step_seconds if step_seconds is not None else budget.decision_seconds(share, steps_left),
                      time.monotonic() - start)
        step[0] += 1
        return {name: bool(value) for name, value in reply.action.items()}

    return Player(decide=decide, horizon=session.horizon, state_fluents=frozenset(session.state_names),
                  action_fluents=frozenset(session.action_fluents), start_round=start_round, close=session.close,
                  summary=budget.summary, round_summary=budget.round_summary,
                  state_values={n: v for n, v in zip(session.state_names, named, strict=True) if v})
