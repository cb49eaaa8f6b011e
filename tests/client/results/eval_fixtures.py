"""Small hand-built MDPs and test agents for the evaluation, store, replay and leaderboard tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, Diagnostics, Option
from planner.mdp import FactoredMDP
from tests.agents.mdps import build_mdp

ACTION_COSTS = (0.0, -0.1, -0.25, -0.4)


def costly_mdp(horizon: int = 40, name: str = "costly") -> FactoredMDP:
    """Three boolean variables, noop + one action per variable, each with a distinct cost.

    P(x_i' = 1 | x_i, a) = 0.95 when a sets i, else 0.6 (x_i = 1) or 0.2 (x_i = 0); R = sum_i x_i + cost(a).
    Two different actions always give different rewards in the same state, so a changed action shows in its reward.
    """
    n_actions = len(ACTION_COSTS)
    tables, rewards = [], []
    for i in range(3):
        table = np.zeros((2, n_actions, 2))
        for x in range(2):
            for a in range(n_actions):
                p = 0.95 if a == i + 1 else (0.6 if x else 0.2)
                table[x, a] = [1 - p, p]
        tables.append(table)
        rewards.append(((i,), np.repeat(np.array([[0.0], [1.0]]), n_actions, axis=1)))
    rewards.append(((), np.array(ACTION_COSTS)))
    return build_mdp(name, [2, 2, 2], [(0,), (1,), (2,)], tables, rewards, n_actions, [0, 1, 0], horizon)


def save_costly(directory: Path, horizon: int = 40, name: str = "costly") -> Path:
    path = directory / f"{name}.npz"
    costly_mdp(horizon, name).save(path)
    return path


class GreedyLookaheadAgent(Agent):
    """A test planner with a lookahead option: with lookahead >= 5 it sets the first false variable, else the last."""

    name = "test_lookahead"
    options = (SEED_OPTION, LOOKAHEAD_OPTION, Option("bias", float, 0.0, "unused knob"))

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        false = np.flatnonzero(state == 0)
        target = int(false[0]) if false.size and self.config["lookahead"] >= 5 else self.mdp.n_states - 1
        return Diagnostics(action=target + 1, value=float(state.sum()), iterations=self.lookahead_for(steps_left))


class FailingAgent(Agent):
    """Raises at step ``fail_at`` (counted from the episode start) of every episode whose seed is odd."""

    name = "test_failing"
    options = (SEED_OPTION, Option("fail_at", int, 5, "step at which odd-seed episodes raise"))

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.odd = seed is not None and seed % 2 == 1
        self.t = 0

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        self.t += 1
        if self.odd and self.t > self.config["fail_at"]:
            raise RuntimeError("planner exploded on purpose")
        return Diagnostics(action=0)


class RefusingAgent(Agent):
    """Refuses every MDP at construction, as a planner does with an instance too large for it."""

    name = "test_refusing"

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        raise ValueError(f"{mdp.name} is too large for me")

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        raise AssertionError("never built")


TEST_AGENTS = {
    "test_refusing": "tests.client.results.eval_fixtures:RefusingAgent",
    "test_lookahead": "tests.client.results.eval_fixtures:GreedyLookaheadAgent",
    "test_failing": "tests.client.results.eval_fixtures:FailingAgent",
}
