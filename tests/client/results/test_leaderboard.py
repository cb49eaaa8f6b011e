"""Leaderboard math on hand-built stores: floor clipping, ceilings (best competitor, exact optima, file), standard
errors, best-of-lookahead, references apart from competitors, averages, convergence, and the command line."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np
import pytest

from client.commands.cli import main
from client.results.leaderboard import build, ippc_score
from client.results.render import render_markdown
from client.results.store import EpisodeRecord, RunInfo, RunKey, StepRecord, Store
from client.results.tables import ippc2011_floors, read_ceilings, read_table
from client.stats import mean_se

FLOORS = {("sysadmin", 1): 10.0, ("sysadmin", 2): 0.0, ("elevators", 1): -50.0}
S1, S2, E1 = "sysadmin_inst_mdp__1", "sysadmin_inst_mdp__2", "elevators_inst_mdp__1"


def add(store: Store, agent: str, lookahead: int, instance: str, returns: list[float], options: str = "{}",
        converged: list[bool | None] | None = None) -> int:
    """Store ``returns`` as ok episodes (indices continuing the stored ones); with ``converged``, every episode gets
    one step per value whose diagnostics report it."""
    run = store.ensure_run(RunKey(agent, options, lookahead), RunInfo({}, "v", "h", "c", 1, "local"))
    start = len(store.existing_episodes(run, instance))
    steps = tuple(StepRecord(t, np.zeros(1, dtype=np.int64), 0, 0.0, 0.0, {"converged": c})
                  for t, c in enumerate(converged or []))
    for k, total in enumerate(returns):
        store.write_episode(EpisodeRecord(run, instance, start + k, 1000 + start + k, "ok", total, 0.0, steps, None))
    return run


def fail(store: Store, agent: str, instance: str, count: int, options: str = "{}") -> None:
    run = store.ensure_run(RunKey(agent, options, 0), RunInfo({}, "v", "h", "c", 1, "local"))
    for k in range(count):
        store.write_episode(EpisodeRecord(run, instance, k, 1000 + k, "failed", None, 0.0, (), None, "too large"))


@pytest.fixture
def store(tmp_path: Path) -> Store:
    """Two planners with lookaheads 4 and 9 and noop, on two sysadmin instances and one elevators instance."""
    with Store(tmp_path / "board.sqlite") as s:
        add(s, "plan", 4, S1, [20.0, 30.0, 40.0])      # mean 30
        add(s, "plan", 9, S1, [50.0, 60.0])            # mean 55  <- best of plan on S1
        add(s, "plan", 4, S2, [8.0, 12.0])             # mean 10  <- best of plan on S2
        add(s, "plan", 9, S2, [1.0, 3.0])              # mean 2
        add(s, "other", 4, S1, [12.0, 14.0, 16.0, 18.0])  # mean 15
        add(s, "other", 9, S2, [-4.0, -6.0])           # mean -5: below the floor 0
        add(s, "other", 4, E1, [-30.0, -34.0])         # mean -32 (plan never ran on E1)
        add(s, "noop", 0, S1, [5.0])                   # one episode: no SE; below the floor 10
        add(s, "noop", 0, S2, [4.0, 6.0])              # mean 5
        add(s, "noop", 0, E1, [-40.0, -44.0])          # mean -42: above the best competitor
        # a failed episode never counts
        run = add(s, "noop", 0, E1, [])
        s.write_episode(EpisodeRecord(run, E1, 2, 7, "failed", None, 0.0, (), None, "boom"))
        yield s


def test_mean_and_standard_error_match_the_statistics_module() -> None:
    values = [3.0, -1.5, 7.25, 0.0, 2.0]
    mean, se = mean_se(values)
    assert mean == pytest.approx(statistics.fmean(values))
    assert se == pytest.approx(statistics.stdev(values) / math.sqrt(len(values)))
    assert math.isnan(mean_se([4.0])[1])


def test_ippc_score_formula() -> None:
    assert ippc_score(15.0, 10.0, 30.0) == pytest.approx((15 - 10) / (30 - 10))
    assert ippc_score(5.0, 10.0, 30.0) == 0.0  # clipped at the floor
    assert ippc_score(30.0, 10.0, 30.0) == 1.0
    assert ippc_score(35.0, 10.0, 30.0) == pytest.approx(1.25)  # above a user ceiling
    assert ippc_score(9.0, 10.0, 9.5) == 0.0 and ippc_score(11.0, 10.0, 9.5) is None


def test_best_lookahead_cells_scores_and_averages(store: Store) -> None:
    board = build(store, "best-lookahead", "best", FLOORS)
    plan1, plan2 = board.cells["plan", S1], board.cells["plan", S2]
    assert (plan1.lookahead, plan1.mean, plan1.episodes) == (9, 55.0, 2)
    assert (plan2.lookahead, plan2.mean) == (4, 10.0)
    assert plan1.se == pytest.approx(statistics.stdev([50.0, 60.0]) / math.sqrt(2))
    # ceilings: the best competitor mean per instance (55 on S1, 10 on S2, -32 on E1); noop never sets it
    assert {c.ceiling for c in board.cells.values() if c.instance == S1} == {55.0}
    assert board.yardsticks[E1].ceiling == -32.0 and board.yardsticks[E1].source == "best"
    assert plan1.score == 1.0 and plan2.score == 1.0
    assert board.cells["other", S1].score == pytest.approx((15 - 10) / (55 - 10))
    assert board.cells["other", S2].score == 0.0  # mean -5 below the floor 0
    assert board.cells["noop", S1].score == 0.0 and math.isnan(board.cells["noop", S1].se)
    assert board.cells["noop", S2].score == pytest.approx((5 - 0) / (10 - 0))
    assert board.cells["noop", E1].score == pytest.approx((-42 + 50) / (-32 + 50))
    assert board.cells["noop", E1].episodes == 2
    # domain averages: a competitor's missing cell counts 0; overall: mean of the domains
    assert board.domains["plan", "sysadmin"].score == 1.0
    assert board.domains["plan", "elevators"].score == 0.0 and board.domains["plan", "elevators"].missing == 1
    assert board.overall["plan"].score == pytest.approx((1.0 + 0.0) / 2)
    assert board.overall["other"].score == pytest.approx(((5 / 45 + 0.0) / 2 + 1.0) / 2)
    assert board.overall["noop"].score == pytest.approx(((0.0 + 0.5) / 2 + 8 / 18) / 2)
    assert board.entries == ["other", "plan", "noop"]  # competitors best first, then the references


def test_references_are_never_ranked_and_never_change_the_competitors(store: Store) -> None:
    before = build(store, "best-lookahead", "best", FLOORS)
    add(store, "exact", 0, S1, [80.0, 90.0, 85.0])
    add(store, "exact", 0, S2, [30.0, 31.0, 32.0])
    add(store, "exact", 0, E1, [0.0, 2.0])
    after = build(store, "best-lookahead", "best", FLOORS)
    assert after.info["exact"].is_reference and after.overall["exact"].score > after.overall["other"].score
    assert after.overall["exact"].rank is None and after.overall["noop"].rank is None
    assert after.competitors == ["other", "plan"] and after.references == ["exact", "noop"]
    for entry in after.competitors:  # same scores and ranks as without the reference (same seed)
        assert after.overall[entry] == before.overall[entry]
        assert all(after.cells[k] == before.cells[k] for k in before.cells if k[0] == entry)
    assert after.cells["exact", S1].score == pytest.approx((85 - 10) / (55 - 10))  # above 1: beats the best


def test_a_refused_instance_is_not_available_for_a_reference_never_zero(store: Store) -> None:
    add(store, "exact", 0, S1, [55.0, 55.0])
    add(store, "exact", 0, S2, [10.0, 10.0])
    fail(store, "exact", E1, 3)  # refused elevators
    board = build(store, "best-lookahead", "best", FLOORS)
    assert ("exact", E1) not in board.cells and board.failed["exact", E1] == 3
    assert board.domains["exact", "elevators"].score is None  # not available, not 0
    assert board.domains["exact", "sysadmin"].score == 1.0
    assert board.overall["exact"].score == 1.0  # the mean over the one domain where it is available
    assert (board.overall["exact"].domains, board.overall["exact"].of_domains) == (1, 2)


def test_a_competitor_with_only_failed_episodes_is_listed_unranked(store: Store) -> None:
    fail(store, "broken", S1, 2)
    board = build(store, "best-lookahead", "best", FLOORS)
    assert "broken" in board.competitors and board.failed["broken", S1] == 2
    assert board.overall["broken"].score is None and board.overall["broken"].rank is None
    lines = render_markdown(board).splitlines()
    assert "| - | broken | - | - | n/a |" in lines and "| broken | - (2 failed) | - |" in lines


def test_per_lookahead_entries(store: Store) -> None:
    board = build(store, "per-lookahead", "best", FLOORS)
    assert set(board.entries) == {"plan@4", "plan@9", "other@4", "other@9", "noop"}
    assert board.cells["plan@4", S1].score == pytest.approx((30 - 10) / (55 - 10))
    assert board.cells["plan@9", S2].score == pytest.approx((2 - 0) / (10 - 0))
    assert ("other@9", S1) not in board.cells
    assert board.domains["other@9", "sysadmin"].missing == 1


def test_exact_at_k_is_one_reference_per_lookahead_under_both_protocols(store: Store) -> None:
    add(store, "exact", 0, S1, [50.0, 52.0], options='{"lookahead":9}')
    add(store, "exact", 0, S1, [40.0, 42.0], options='{"lookahead":4}')
    add(store, "exact", 0, S1, [70.0, 72.0])
    for protocol in ("best-lookahead", "per-lookahead"):
        board = build(store, protocol, "best", FLOORS)
        assert {"exact", "exact@4", "exact@9"} <= set(board.references)
        assert board.cells["exact@9", S1].mean == 51.0 and board.cells["exact@9", S1].lookahead == 9
        assert "exact[lookahead=9]" not in board.entries


def test_ceiling_file_with_fallback_to_the_best_competitor(store: Store, tmp_path: Path) -> None:
    ceilings = tmp_path / "ceilings.csv"
    ceilings.write_text("domain,instance,ceiling,source\nsysadmin,1,100,hand\nsysadmin,2,20,hand\n")
    board = build(store, "best-lookahead", str(ceilings), FLOORS)
    assert board.cells["plan", S1].score == pytest.approx((55 - 10) / (100 - 10))
    assert board.cells["noop", S2].score == pytest.approx((5 - 0) / (20 - 0))
    assert board.yardsticks[S1].source == "file"
    assert board.yardsticks[E1].source == "best*" and board.yardsticks[E1].ceiling == -32.0
    assert board.cells["other", E1].score == 1.0


def test_exact_ceiling_uses_the_optima_where_known(store: Store) -> None:
    board = build(store, "best-lookahead", "exact", FLOORS, optima={("sysadmin", 1): 70.0})
    assert board.yardsticks[S1].source == "optimum" and board.yardsticks[S1].ceiling == 70.0
    assert board.cells["plan", S1].score == pytest.approx((55 - 10) / (70 - 10))
    assert board.yardsticks[S2].source == "best*" and board.cells["plan", S2].score == 1.0
    assert board.optima == {S1: 70.0}
    assert not any("no exact optima" in w for w in board.warnings)
    unknown = build(store, "best-lookahead", "exact", FLOORS, optima={})
    assert any("no exact optima are shipped" in w for w in unknown.warnings)


@pytest.mark.parametrize("text, message", [
    ("domain,instance,max\nsysadmin,1,3\n", "the header must begin with domain,instance,ceiling"),
    ("domain,instance,ceiling\nsysadmin,one,3\n", "line 2: expected domain,integer instance,number"),
    ("domain,instance,ceiling\nsysadmin,1\n", "line 2: expected domain,integer instance,number"),
    ("domain,instance,ceiling\nsysadmin,1,3\nsysadmin,1,4\n", "line 3: sysadmin instance 1 appears twice"),
    ("domain,instance,ceiling\nsysadmin,1,inf\n", "line 2: ceiling must be finite"),
])
def test_bad_ceiling_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "c.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_ceilings(path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_ceilings(tmp_path / "missing.csv")


def test_tables_keep_their_provenance_columns_out_of_the_values() -> None:
    text = "domain,instance,optimum,command,code_version\nsysadmin,1,353.2,ippc plan,abc\n\nrecon,2,1.5,x,y\n"
    assert read_table(text, ("optimum",), "optima.csv") == {("sysadmin", 1): 353.2, ("recon", 2): 1.5}


def test_an_instance_without_floor_is_shown_but_not_scored(store: Store) -> None:
    add(store, "plan", 4, "costly", [1.0, 2.0])
    board = build(store, "best-lookahead", "best", FLOORS)
    assert board.cells["plan", "costly"].score is None
    assert "costly: no IPPC 2011 floor, so no score" in board.warnings
    assert board.overall["plan"].score == pytest.approx(0.5)  # unchanged: the unscored instance is not averaged


def test_failed_episodes_and_unequal_counts_are_warned_about(store: Store) -> None:
    warnings = build(store, "best-lookahead", "best", FLOORS).warnings
    assert f"{E1}: 1 failed episode(s) of noop are not counted" in warnings
    assert f"{S1}: the entries have unequal episode counts (1-4)" in warnings
    assert not any(S2 in w for w in warnings)


def test_shipped_floors() -> None:
    floors = ippc2011_floors()
    assert len(floors) == 80
    assert {d for d, _ in floors} == {"crossing_traffic", "elevators", "game_of_life", "navigation", "recon",
                                      "skill_teaching", "sysadmin", "traffic"}
    assert all(floors["recon", k] == 0.0 for k in range(1, 11))  # as documented in client/results/data/README.md


def test_convergence_is_the_fraction_of_reporting_decisions(store: Store) -> None:
    add(store, "vbp", 4, S1, [40.0, 41.0], converged=[True, False, False, True])     # 4 of 8 decisions
    add(store, "vbp", 9, S2, [9.0, 8.0, 7.0], converged=[True, True, True, False])  # 9 of 12
    add(store, "random", 0, S1, [1.0], converged=[None, None])                        # does not report
    board = build(store, "best-lookahead", "best", FLOORS)
    assert board.cells["vbp", S1].converged == 0.5 and board.cells["vbp", S1].decisions == 8
    assert board.cells["vbp", S2].converged == 0.75
    assert board.converged("vbp") == pytest.approx(13 / 20)
    assert board.cells["random", S1].converged is None and board.converged("random") is None
    assert board.cells["plan", S1].converged is None  # no steps stored at all


def test_markdown_output(store: Store) -> None:
    board = build(store, "best-lookahead", "best", FLOORS)
    lines = render_markdown(board).splitlines()
    se = board.overall["other"].se
    assert 0 < se < 0.028 / 2 and board.overall["plan"].se == 0.0  # plan is the best on both scored instances
    assert lines[0] == "# Leaderboard"
    assert any(line.startswith("- Rank (competitors only): B ranks ahead of A when") for line in lines)
    top = lines.index("## Competitors")
    assert lines[top + 2:top + 6] == ["| rank | entry | elevators | sysadmin | overall ± SE |", "|---|---|---|---|---|",
                                      f"| 1 | other | 1.00 | 0.06 | 0.528 ± {se:.3f} |",
                                      "| 2 | plan | 0.00 (1 missing) | 1.00 | 0.500 ± 0.000 |"]
    refs = lines.index("## References (yardsticks, never ranked)")
    assert lines[refs + 4] == "| noop | IPPC baseline: the noop action at every step | 0.44 | 0.25 | 0.347 ± n/a |"
    sysadmin = lines.index("## sysadmin")
    # SE of [50, 60]: 10 / sqrt(2) / sqrt(2) = 5; of [12, 14, 16, 18]: sqrt(20 / 3) / 2 = 1.29; score 5 / 45 = 0.11
    assert lines[sysadmin + 2:sysadmin + 10] == [
        "| entry | 1 | 2 |", "|---|---|---|", "| IPPC floor | 10.00 | 0.00 |", "| ceiling | 55.00 best | 10.00 best |",
        "| other | 15.00 ± 1.29 (0.11) @4 n=4 | -5.00 ± 1.00 (0.00) @9 |",
        "| plan | 55.00 ± 5.00 (1.00) @9 | 10.00 ± 2.00 (1.00) @4 |", "| (references) |  |  |",
        "| noop | 5.00 ± n/a (0.00) n=1 | 5.00 ± 1.00 (0.50) |"]


def test_cli_leaderboard(store: Store, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = str(store.path)
    assert main(["leaderboard", "--db", db, "--runs", "--protocol", "per-lookahead", "--out", str(tmp_path / "o"),
                 "--bootstrap", "200", "--convergence"]) == 0
    out = capsys.readouterr().out
    assert "plan@9" in out and "wrote" in out and (tmp_path / "o" / "returns_per_lookahead.png").exists()
    assert "unfinished" in out  # the runs table
    assert "Rank (competitors only): B ranks ahead of A" in out and "200 resamples (seed 0)" in out
    empty = tmp_path / "empty.sqlite"
    Store(empty).close()
    assert main(["leaderboard", "--db", str(empty)]) == 2
    assert "holds no finished episodes yet" in capsys.readouterr().err
    assert main(["leaderboard", "--db", db, "--ceiling", str(tmp_path / "nope.csv")]) == 2
    assert "--ceiling: no such file" in capsys.readouterr().err
    assert main(["leaderboard", "--db", db, "--bootstrap", "1"]) == 2
    assert "at least 2 resamples" in capsys.readouterr().err
    assert main(["leaderboard", "--db", db, "--out", str(tmp_path / "o"), "--domain-order", "sysadmin,chess"]) == 2
    assert "--domain-order: no episodes of chess" in capsys.readouterr().err
