"""What the benchmarks share: instance selection, realistic mid-episode states, timed decisions and the projection
of a run's cost from timed instances to untimed ones.

The scripts run as ``python bench/NAME.py``, so they import this module as ``common`` (its folder is on sys.path).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from client.results.instances import COLLECTION, parse_instance_spec
from planner.agents.base import Agent
from planner.mdp import FactoredMDP
from planner.simulator import Simulator


def instance_names(spec: str) -> list[str]:
    """``sysadmin:1,5;elevators:1`` or ``all:1,5,10`` -> competition names: ``ippc evaluate``'s instance specs, with
    ``all`` for every shipped domain and ``;`` between domains."""
    return [ref.source for ref in parse_instance_spec(spec.replace(";", ",").replace("all:", f"{COLLECTION}:"))]


def instance_size(mdp: FactoredMDP) -> int:
    """State variables x legal joint actions: the (variable, action) pairs one lookahead step of a planner touches,
    the size in which ``interpolate_by_size`` projects a domain's untimed instances."""
    return mdp.n_states * mdp.n_actions


def interpolate_by_size(timed: list[tuple[float, float]], size: float) -> float:
    """Seconds at ``size`` from ``timed`` (size, seconds) pairs of one run on instances of one domain: piecewise
    linear in the size between the timed sizes (their mean where several share one size), the smallest size's value
    below them, and proportional to the size beyond the largest (a lookahead step is at least linear in its size)."""
    if not timed:
        raise ValueError("no timed instance to interpolate from")
    by_size: dict[float, list[float]] = defaultdict(list)
    for s, seconds in timed:
        by_size[float(s)].append(seconds)
    sizes = sorted(by_size)
    values = [float(np.mean(by_size[s])) for s in sizes]
    if size > sizes[-1]:
        return values[-1] * size / sizes[-1]
    return float(np.interp(size, sizes, values))


def random_trajectory(mdp: FactoredMDP, length: int) -> list[np.ndarray]:
    """States s_0 .. s_{length-1}, each (n,), of a uniformly random episode (simulator and policy seed 0)."""
    rng = np.random.default_rng(0)
    sim = Simulator(mdp, 0)
    states = [sim.reset()]
    for t in range(min(length, mdp.horizon + 1) - 1):
        states.append(sim.step(states[-1], int(rng.integers(mdp.n_actions)), t)[0])
    return states


@dataclass(frozen=True)
class TimedDecisions:
    """Wall and process CPU seconds of consecutive decisions, and the state after the last one, (n,)."""

    wall: list[float]
    cpu: list[float]
    next_state: np.ndarray


def time_decisions(mdp: FactoredMDP, agent: Agent, start: int, decisions: int,
                   states: list[np.ndarray] | None, seed: int = 0) -> TimedDecisions:
    """Time the decisions at steps ``start`` .. ``start + decisions - 1`` (as in an episode: ``steps_left = horizon
    - t``, the agent keeps its warm starts from one decision to the next).

    ``states``: the trajectory to decide on (from step ``start``), or None for the agent's own episode (simulator
    ``seed``; the decisions before ``start`` are played untimed). The caller resets the agent.
    """
    sim = Simulator(mdp, seed)
    state = sim.reset()
    wall, cpu = [], []
    for t in range(start if states is not None else 0, min(start + decisions, mdp.horizon)):
        if states is not None:
            state = states[t]
        begin, begin_cpu = time.perf_counter(), time.process_time()
        action = agent.act(state, mdp.horizon - t)
        if t >= start:
            wall.append(time.perf_counter() - begin)
            cpu.append(time.process_time() - begin_cpu)
        if states is None:
            state, _ = sim.step(state, action, t)
    return TimedDecisions(wall, cpu, state)
