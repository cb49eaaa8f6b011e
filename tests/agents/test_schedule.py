"""Time schedules (planner.agents.schedule): the capped weights keep the total, the shares add up to the time left."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.schedule import capped_weights, decision_fraction, linear_weights, weights_left


@pytest.mark.parametrize("seed", range(20))
def test_capped_weights_clip_the_largest_and_scale_the_rest_to_the_same_total(seed: int) -> None:
    rng = np.random.default_rng(seed)
    weights = rng.uniform(0.05, 3.0, size=int(rng.integers(1, 60)))
    weights *= len(weights) / weights.sum()                                 # mean 1, as a schedule's
    cap = float(rng.uniform(1.0, 1.2 * weights.max()))
    capped = capped_weights(weights, cap)
    assert capped.sum() == pytest.approx(weights.sum()) and capped.max() <= cap + 1e-12
    free = capped < cap - 1e-12
    if free.any():
        ratios = capped[free] / weights[free]
        assert np.allclose(ratios, ratios[0]) and ratios[0] >= 1.0 - 1e-12   # one common scale, never down
        assert weights[~free].min(initial=np.inf) >= weights[free].max() - 1e-12  # the clipped are the largest


def test_capped_linear_weights_and_a_cap_below_the_mean() -> None:
    linear = linear_weights(40)
    assert linear.mean() == pytest.approx(1.0) and linear[-1] == pytest.approx(80 / 41)
    np.testing.assert_array_equal(capped_weights(linear, 2.0), linear)      # nothing above the cap: unchanged
    assert capped_weights(linear, 1.5).tolist().count(1.5) > 1
    np.testing.assert_array_equal(capped_weights(np.ones(5), 0.5), np.full(5, 0.5))


def test_the_fractions_of_a_schedule_spend_the_time_left_exactly() -> None:
    """Each decision taking its fraction of what is left, the episode spends its whole time, in the weights'
    proportions; flat is 1 / steps_left."""
    for weights in (None, capped_weights(linear_weights(12), 1.4)):
        left, spent = 60.0, []
        for k in range(12, 0, -1):
            spent.append(left * decision_fraction(weights, k))
            left -= spent[-1]
        assert left == pytest.approx(0.0, abs=1e-9)
        expected = np.ones(12) if weights is None else weights[::-1]
        np.testing.assert_allclose(spent, 60.0 * expected / expected.sum())
    assert weights_left(None, 7) == 7 and weights_left([1.0, 2.0], 4) == 7.0   # past the horizon: the last weight
    assert decision_fraction([1.0, 3.0], 2) == 0.75
