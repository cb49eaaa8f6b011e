"""bench/common.py's projection of a run's cost to untimed instances (``evaluation_cost.py --sample``)."""

from __future__ import annotations

import pytest

from bench.common import instance_size, interpolate_by_size
from planner.rddl import catalog


def test_instance_index_of_competition_names_only() -> None:
    """``--sample`` reads instance numbers with the catalog's own name rule."""
    assert catalog.competition_index("sysadmin_inst_mdp__10") == 10
    assert catalog.competition_index("game_of_life_inst_mdp__3") == 3
    assert catalog.competition_index("results/custom.npz") is None


def test_instance_size_is_state_variables_times_actions() -> None:
    mdp = catalog.load("sysadmin_inst_mdp__1")
    assert instance_size(mdp) == mdp.n_states * mdp.n_actions


def test_interpolation_between_timed_sizes_is_linear() -> None:
    timed = [(10.0, 1.0), (30.0, 5.0)]
    assert interpolate_by_size(timed, 20.0) == pytest.approx(3.0)
    assert interpolate_by_size(timed, 10.0) == pytest.approx(1.0)


def test_shared_sizes_are_averaged_and_small_sizes_take_the_smallest() -> None:
    timed = [(10.0, 1.0), (10.0, 3.0), (30.0, 6.0)]
    assert interpolate_by_size(timed, 10.0) == pytest.approx(2.0)
    assert interpolate_by_size(timed, 5.0) == pytest.approx(2.0)


def test_beyond_the_largest_size_the_cost_grows_in_proportion() -> None:
    assert interpolate_by_size([(10.0, 1.0), (40.0, 4.0)], 60.0) == pytest.approx(6.0)
    assert interpolate_by_size([(10.0, 2.0)], 25.0) == pytest.approx(5.0)


def test_nothing_timed_is_an_error() -> None:
    with pytest.raises(ValueError, match="no timed instance"):
        interpolate_by_size([], 5.0)
