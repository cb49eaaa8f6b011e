"""The bootstrap of the leaderboard: reproducible from its seed, shrinking with more episodes, equal to the analytic
standard error where the score is linear in one mean, paired across entries, and ranks only where resolved."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np
import pytest

from client.results.bootstrap import resample_means, resolved_ranks
from client.results.leaderboard import build
from client.results.store import Store
from tests.client.results.test_leaderboard import add

FLOORS = {("sysadmin", k): 0.0 for k in range(1, 11)}
S1, S2 = "sysadmin_inst_mdp__1", "sysadmin_inst_mdp__2"
BASE = [31.0, 45.0, 38.0, 52.0, 29.0, 41.0, 47.0, 35.0, 44.0, 39.0]  # mean 40.1


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "boot.sqlite"


def test_the_same_seed_gives_the_same_standard_errors_another_seed_others(db: Path) -> None:
    with Store(db) as store:
        add(store, "a", 4, S1, BASE)
        add(store, "b", 4, S1, [v + 3 for v in reversed(BASE)])
        add(store, "a", 4, S2, BASE[::-1])
        add(store, "b", 4, S2, BASE)
        first, again = build(store, floors=FLOORS, seed=7), build(store, floors=FLOORS, seed=7)
        other = build(store, floors=FLOORS, seed=8)
    assert first.overall == again.overall and first.domains == again.domains
    assert first.overall["a"].se != other.overall["a"].se
    assert first.overall["a"].se == pytest.approx(other.overall["a"].se, rel=0.3)


def test_the_standard_error_shrinks_with_more_episodes(db: Path) -> None:
    """The same empirical distribution with four times the episodes: the bootstrap SE halves (sqrt(n))."""
    with Store(db) as store:
        add(store, "few", 4, S1, BASE)
        add(store, "many", 4, S1, BASE * 4)
        add(store, "best", 4, S1, [80.0] * 10)  # sets the ceiling: 80, every resample
        board = build(store, "per-lookahead", floors=FLOORS, resamples=2000)
    few, many = board.overall["few@4"].se, board.overall["many@4"].se
    assert few > 0 and many > 0
    assert many / few == pytest.approx(0.5, abs=0.08)


def test_a_score_linear_in_one_mean_has_the_analytic_standard_error(db: Path, tmp_path: Path) -> None:
    """With a fixed ceiling and every mean above the floor, score = (mean - floor) / (ceiling - floor): its
    bootstrap SE is the plug-in SE of the mean, sd(ddof 0) / sqrt(n), over (ceiling - floor)."""
    ceilings = tmp_path / "c.csv"
    ceilings.write_text("domain,instance,ceiling\nsysadmin,1,100\n")
    with Store(db) as store:
        add(store, "a", 4, S1, BASE)
        board = build(store, ceiling=str(ceilings), floors=FLOORS, resamples=4000, seed=1)
    plug_in = statistics.pstdev(BASE) / math.sqrt(len(BASE)) / 100
    assert board.overall["a"].score == pytest.approx(statistics.fmean(BASE) / 100)
    assert board.overall["a"].se == pytest.approx(plug_in, rel=0.06)


def test_resamples_are_paired_across_runs_and_independent_of_the_other_runs() -> None:
    values = np.array(BASE)
    alone = resample_means({(0, 0): values}, 1, [S1], 50, seed=3)
    shifted = resample_means({(0, 0): values, (1, 0): values + 5.0, (2, 0): np.arange(30.0)}, 3, [S1], 50, seed=3)
    np.testing.assert_array_equal(shifted[:, 0, 0], alone[:, 0, 0])      # another run changes nothing
    np.testing.assert_allclose(shifted[:, 1, 0] - shifted[:, 0, 0], 5.0)  # same episodes: the paired difference
    assert np.std(shifted[:, 0, 0]) > 0


def test_entries_within_their_uncertainty_share_a_rank(db: Path) -> None:
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 15.0, size=(2, 10, 30))
    with Store(db) as store:
        for k in range(1, 3):
            inst = f"sysadmin_inst_mdp__{k}"
            add(store, "leader", 4, inst, list(100 + noise[k - 1, 0]))
            add(store, "close", 4, inst, list(100 + noise[k - 1, 1]))  # independent noise, same mean
            add(store, "behind", 4, inst, list(20 + noise[k - 1, 2]))   # far behind
            add(store, "noop", 0, inst, [200.0] * 30)                    # a reference far ahead
        board = build(store, floors=FLOORS, resamples=500)
    ranks = {e: board.overall[e].rank for e in board.entries}
    assert ranks["leader"] == 1 and ranks["close"] == 1
    assert ranks["behind"] == 3
    assert ranks["noop"] is None


def test_rank_rule_on_replicates() -> None:
    point = np.array([0.80, 0.79, 0.50, 0.95])
    rng = np.random.default_rng(0)
    replicates = point + rng.normal(0.0, 0.02, size=(400, 4))
    eligible = np.array([True, True, True, False])  # the last one is a reference
    assert resolved_ranks(point, replicates, eligible) == [1, 1, 3, None]
    # deterministic entries: any difference is resolved, equal scores share the rank
    flat = np.tile(np.array([0.5, 0.5, 0.4]), (10, 1))
    assert resolved_ranks(flat[0], flat, np.ones(3, dtype=bool)) == [1, 1, 3]


def test_a_single_episode_cell_gives_no_standard_error_and_no_rank(db: Path) -> None:
    with Store(db) as store:
        add(store, "a", 4, S1, [10.0])
        add(store, "b", 4, S1, [5.0, 6.0])
        board = build(store, floors=FLOORS)
    assert math.isnan(board.overall["a"].se) and board.overall["a"].rank is None
    assert board.overall["b"].rank == 1
    assert any("a: a scored cell with a single episode" in w for w in board.warnings)
