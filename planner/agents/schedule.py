"""Time schedules: how an anytime agent spreads an episode's planning time over its decisions.

A schedule is an array of weights ``w`` (H,) indexed by steps left minus one (``w[k - 1]`` is the weight of the
decision with ``k`` of the H steps left) with mean 1, so that a decision's budget is ``seconds * w[k - 1]`` and the
episode's total is the flat schedule's ``H * seconds``. Agents expose theirs with ``Agent.schedule_weights`` (None:
flat); the competition players and the daemon then share the time left over the decisions left in proportion to
the weights (``decision_fraction``) instead of evenly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def linear_weights(horizon: int) -> np.ndarray:
    """The linear schedule's weights (H,): the decision with ``k`` steps left weighs ``2k / (H + 1)``."""
    return 2.0 * np.arange(1, horizon + 1) / (horizon + 1)


def capped_weights(weights: np.ndarray, cap: float) -> np.ndarray:
    """``weights`` (H,) with none above ``cap``: the ones above it are clipped and the others scaled up by one
    common factor until the total is unchanged (water filling), so the mean stays the same where ``cap`` is at
    least the mean; with a lower cap every weight is ``cap`` (the largest total a schedule under it can have)."""
    weights = np.asarray(weights, dtype=np.float64)
    total = float(weights.sum())
    if cap * len(weights) <= total:
        return np.full(len(weights), float(cap))
    clipped = np.zeros(len(weights), dtype=bool)
    while True:
        free = ~clipped
        scale = (total - cap * clipped.sum()) / float(weights[free].sum())
        over = free & (weights * scale > cap)
        if not over.any():
            return np.where(clipped, cap, weights * scale)
        clipped |= over


def _padded(weights: Sequence[float] | np.ndarray, steps: int) -> np.ndarray:
    """``weights`` as floats, extended to at least ``steps`` entries with its last weight."""
    w = np.asarray(weights, dtype=np.float64)
    return np.concatenate([w, np.full(max(0, steps - len(w)), w[-1])])


def weights_left(weights: Sequence[float] | np.ndarray | None, steps_left: int) -> float:
    """The total weight of the decisions with 1 .. ``steps_left`` steps left (``steps_left`` when flat, None); a
    steps-left beyond the schedule's horizon takes the weight of its last decision."""
    return float(steps_left) if weights is None else float(_padded(weights, steps_left)[:steps_left].sum())


def decision_fraction(weights: Sequence[float] | np.ndarray | None, steps_left: int) -> float:
    """The fraction of the time for the ``steps_left`` decisions left that the next one gets: its weight over
    ``weights_left`` (``1 / steps_left`` when flat)."""
    if weights is None:
        return 1.0 / steps_left
    return float(_padded(weights, steps_left)[steps_left - 1]) / weights_left(weights, steps_left)
