"""The reactivity-avoidance MDP of the paper's appendix ("Reactivity avoidance of MAP and MMAP inference") and the
agents of that experiment that are not planners of ``planner.agents``: SOGBOFA-LC* (the best open-loop plan under
the product approximation) and perfect MAP, each by enumeration, replanning every step."""

from __future__ import annotations

import itertools

import numpy as np

from planner.agents.marginals import ForwardModel
from planner.mdp import FactoredMDP
from planner.paper.inference import conformant_scores, map_scores
from planner.paper.tables import build_mdp, flat_model

# The paper's "T = 7 time steps" are the states x_1..x_7: six transitions. (With seven, an open-loop plan can do
# better than 0.33 — brute force over all 8^7 sequences gives 0.384 — and the example loses its point.)
REACTIVITY_T = 6


def reactivity_mdp() -> FactoredMDP:
    """The reactivity-avoidance MDP of the paper's appendix.

    Variables: x0 = location (6 values, goal 0), x1 = knob (6 values), x2 = clock (T+1 values, deterministic +1);
    T = REACTIVITY_T transitions.
    Actions 0..5 move the location by +a mod 6 (with probability knob/5; else to the goal), action 6 / 7 turn the knob
    down / up; at the goal or after a knob action the location jumps uniformly to 1..5. The reward is read when the
    clock shows T (the state after T transitions): 1.0 at the goal with the knob at 5, 0.33 at the goal with the knob
    below 5. Horizon T + 1 decisions, so the last decision's reward is that terminal reward.
    Start: location 0, knob 5, clock 0.
    """
    T, n_actions = REACTIVITY_T, 8
    loc = np.zeros((6, 6, n_actions, 6))
    jump = np.array([0.0] + [0.2] * 5)
    for x, k, a in itertools.product(range(6), range(6), range(n_actions)):
        if x == 0 or a >= 6:
            loc[x, k, a] = jump
        else:
            loc[x, k, a, (x + a) % 6] += k / 5
            loc[x, k, a, 0] += 1 - k / 5
    knob = np.zeros((6, n_actions, 6))
    for k, a in itertools.product(range(6), range(n_actions)):
        nxt = k - 1 if a == 6 and k > 0 else k + 1 if a == 7 and k < 5 else k
        knob[k, a, nxt] = 1.0
    clock = np.zeros((T + 1, n_actions, T + 1))
    for c in range(T + 1):
        clock[c, :, min(c + 1, T)] = 1.0
    reward = np.zeros((6, 6, T + 1, n_actions))
    reward[0, 5, T, :] = 1.0
    reward[0, :5, T, :] = 0.33
    return build_mdp("reactivity", [6, 6, T + 1], [(0, 1), (1,), (2,)], [loc, knob, clock],
                     [((0, 1, 2), reward)], n_actions, [0, 5, 0], T + 1)


class LCStarAgent:
    """SOGBOFA-LC*: replans every step with the full remaining horizon and plays the first action of the best
    open-loop plan, every plan scored by the product approximation (``planner.paper.inference.conformant_scores``).
    Ties are broken by a generator seeded at ``reset``."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        self.model = ForwardModel(mdp)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, state: np.ndarray, steps_left: int, deadline: float | None = None) -> int:
        return _tie_break(conformant_scores(self.mdp, np.asarray(state), steps_left, self.model), self.rng)


class MAPAgent:
    """Perfect MAP inference, replanning every step: the first action of the most probable (state, action)
    trajectory weighted by exp(lam * return) over the remaining horizon (``lam = 0``: the most probable trajectory,
    the rewards ignored). Ties are broken by a generator seeded at ``reset``."""

    def __init__(self, mdp: FactoredMDP, lam: float) -> None:
        self.flat, self.lam = flat_model(mdp), lam
        with np.errstate(divide="ignore"):
            self.log_p = np.log(self.flat.P)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, state: np.ndarray, steps_left: int, deadline: float | None = None) -> int:
        scores = map_scores(self.log_p, self.flat.R, self.flat.index(np.asarray(state)), steps_left, self.lam)
        return _tie_break(scores, self.rng)


def _tie_break(scores: np.ndarray, rng: np.random.Generator, tol: float = 1e-9) -> int:
    top = float(scores.max())
    best = np.flatnonzero(scores >= top - tol * max(1.0, abs(top)))
    return int(best[0]) if best.size == 1 else int(rng.choice(best))
