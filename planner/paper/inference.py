"""The types of inference of the paper's Table 1, computed exactly by enumeration on small MDPs, and the open-loop
(conformant) optima by brute force.

Pure planning (Figure 2): the factor graph is ``f(x, a) = P(x | a) 1{x_T in goal}`` over T states and T-1 actions, so
every quantity of interest is free of lambda (``f^lambda = f``) and in natural-log units:

* planning    ``log max_pi P(goal)``            (backward induction: max over actions, sum over states)
* MMAP        ``log max_a P(goal | a)``           (every open-loop action sequence)
* MAP         ``log max_{x, a} P(x | a) 1{goal}`` (max-product)
* marginal    ``log sum_a P(goal | a)``           (sum-product, no prior on the actions)
* marginal^U  marginal - (T-1) log N_a           (a uniform prior on the actions)

with MAP <= MMAP <= planning <= marginal and marginal^U <= MMAP, and MAP = MMAP = planning when the dynamics are
deterministic. Each comes with per-first-action scores (the same quantity with a_1 fixed); its next action is their
argmax.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from planner.agents.marginals import ForwardModel
from planner.mdp import FactoredMDP

TYPES = ("map", "mmap", "planning", "marginal", "marginal_u")
_CHUNK = 4096


@dataclass(frozen=True)
class TypeValue:
    """An inference type's value (log units) and its scores per first action (N_a,), the value being their max
    (their log-sum-exp for the marginals)."""

    value: float
    first: np.ndarray


def pure_planning_types(P: np.ndarray, goal: np.ndarray, start: int, horizon: int) -> dict[str, TypeValue]:
    """Every type of ``TYPES`` for dynamics ``P`` (N_a, S, S), the goal mask (S,), the initial state index and
    ``horizon`` T states (T - 1 actions)."""
    n_a = P.shape[0]
    with np.errstate(divide="ignore"):
        log_p = np.log(P)
        log_goal = np.log(goal.astype(float))
        v_plan = goal.astype(float)                         # max_pi P(goal | s) after the remaining actions
        v_map, v_marg = log_goal, log_goal
        for _ in range(horizon - 2):
            v_plan = (P @ v_plan).max(axis=0)
            v_map = (log_p + v_map[None, None, :]).max(axis=2).max(axis=0)
            v_marg = logsumexp(log_p + v_marg[None, None, :], axis=(0, 2))
        plan_first = np.log(P[:, start] @ v_plan)
        map_first = (log_p[:, start] + v_map[None, :]).max(axis=1)
        marg_first = logsumexp(log_p[:, start] + v_marg[None, :], axis=1)
        mmap_first = np.full(n_a, -np.inf)
        for seq in itertools.product(range(n_a), repeat=horizon - 1):
            belief = np.zeros(P.shape[1])
            belief[start] = 1.0
            for a in seq:
                belief = belief @ P[a]
            mmap_first[seq[0]] = max(mmap_first[seq[0]], float(np.log(belief @ goal)))
    uniform = (horizon - 1) * np.log(n_a)
    return {
        "map": TypeValue(float(map_first.max()), map_first),
        "mmap": TypeValue(float(mmap_first.max()), mmap_first),
        "planning": TypeValue(float(plan_first.max()), plan_first),
        "marginal": TypeValue(float(logsumexp(marg_first)), marg_first),
        "marginal_u": TypeValue(float(logsumexp(marg_first)) - uniform, marg_first - uniform),
    }


def _plans(n_actions: int, free: int, steps: int) -> np.ndarray:
    """Every sequence (B, steps) of flat actions over the first ``free`` decisions (the others noop)."""
    heads = np.array(list(itertools.product(range(n_actions), repeat=free)), dtype=np.int64).reshape(-1, free)
    return np.concatenate([heads, np.zeros((len(heads), steps - free), dtype=np.int64)], axis=1)


def _free_decisions(mdp: FactoredMDP, steps: int) -> int:
    """Decisions whose action can matter: all but the last one unless a reward term reads the action (the state
    after the last decision is never rewarded)."""
    return steps if any(term.n_classes > 1 for term in mdp.rewards) else steps - 1


def conformant_scores(mdp: FactoredMDP, state: np.ndarray, steps: int, model: ForwardModel | None = None
                      ) -> np.ndarray:
    """SOGBOFA-LC*: per first action, the best product-approximation value (``planner.agents.marginals``) of an
    open-loop plan of ``steps`` decisions from ``state``, by enumerating every plan: (N_a,)."""
    model = model or ForwardModel(mdp)
    n_a = mdp.n_actions
    free = max(1, _free_decisions(mdp, steps))
    plans = _plans(n_a, free, steps)
    eye = np.eye(n_a)
    mu0 = model.point_marginals(state)
    scores = np.full(n_a, -np.inf)
    for chunk in range(0, len(plans), _CHUNK):
        part = plans[chunk:chunk + _CHUNK]
        values = model.rollout(mu0, list(eye[part.T]))
        np.maximum.at(scores, part[:, 0], values)
    return scores


def map_scores(log_p: np.ndarray, rewards: np.ndarray, start: int, steps: int, lam: float) -> np.ndarray:
    """MAP: per first action, max over trajectories and later actions of ``log P(x | a) + lam * return`` over
    ``steps`` decisions from state index ``start``, for the flat log dynamics ``log_p`` (N_a, S, S) and rewards
    (S, N_a) (``lam = 0``: the most probable trajectory alone): (N_a,)."""
    value = (lam * rewards).max(axis=1)                                         # the last decision
    for _ in range(steps - 2):
        value = (lam * rewards.T + (log_p + value[None, None, :]).max(axis=2)).max(axis=0)
    if steps == 1:
        return lam * rewards[start]
    return lam * rewards[start] + (log_p[:, start] + value[None, :]).max(axis=1)
