"""Leaderboard math on hand-built stores (floor clipping, ceilings, standard errors, best-of-lookahead, averages),
its CSV and Markdown outputs, the plot file and the command line."""

from __future__ import annotations

import csv
import io
import math
import statistics
from pathlib import Path

import pytest

from client.commands.cli import main
from client.results.leaderboard import (
    build,
    ippc2011_floors,
    ippc_score,
    read_ceilings,
    render_domains_csv,
    render_instances_csv,
    render_markdown,
    write_outputs,
)
from client.results.store import EpisodeRecord, RunInfo, RunKey, Store
from client.stats import mean_se

FLOORS = {("sysadmin", 1): 10.0, ("sysadmin", 2): 0.0, ("elevators", 1): -50.0}
S1, S2, E1 = "sysadmin_inst_mdp__1", "sysadmin_inst_mdp__2", "elevators_inst_mdp__1"


def add(store: Store, agent: str, lookahead: int, instance: str, returns: list[float], options: str = "{}") -> int:
    run = store.ensure_run(RunKey(agent, options, lookahead), RunInfo({}, "v", "h", "c", 1, "local"))
    start = len(store.existing_episodes(run, instance))
    for k, total in enumerate(returns):
        store.write_episode(EpisodeRecord(run, instance, start + k, 1000 + start + k, "ok", total, 0.0, (), None))
    return run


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
        add(s, "noop", 0, S1, [5.0])                   # one episode: no SE; below the floor 10
        add(s, "noop", 0, S2, [4.0, 6.0])              # mean 5
        add(s, "noop", 0, E1, [-40.0, -44.0])          # mean -42 (plan and other never ran on E1)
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
    # ceilings: the best compared mean per instance (55 on S1, 10 on S2, -42 on E1)
    assert {c.ceiling for c in board.cells.values() if c.instance == S1} == {55.0}
    assert plan1.score == 1.0 and plan2.score == 1.0
    assert board.cells["other", S1].score == pytest.approx((15 - 10) / (55 - 10))
    assert board.cells["other", S2].score == 0.0  # mean -5 below the floor 0
    assert board.cells["noop", S1].score == 0.0 and math.isnan(board.cells["noop", S1].se)
    assert board.cells["noop", S2].score == pytest.approx((5 - 0) / (10 - 0))
    assert board.cells["noop", E1].score == 1.0 and board.cells["noop", E1].episodes == 2
    # domain averages: a missing cell counts 0; overall: mean of the domains
    assert board.domains["plan", "sysadmin"].score == 1.0
    assert board.domains["plan", "elevators"].score == 0.0 and board.domains["plan", "elevators"].missing == 1
    assert board.overall["plan"] == pytest.approx((1.0 + 0.0) / 2)
    assert board.overall["noop"] == pytest.approx(((0.0 + 0.5) / 2 + 1.0) / 2)
    assert board.overall["other"] == pytest.approx(((5 / 45 + 0.0) / 2 + 0.0) / 2)
    assert board.entries == ["noop", "plan", "other"]  # best overall first


def test_failed_episodes_and_unequal_counts_are_warned_about(store: Store) -> None:
    warnings = build(store, "best-lookahead", "best", FLOORS).warnings
    assert f"{E1}: 1 failed episode(s) of noop are not counted" in warnings
    assert f"{S1}: the entries have unequal episode counts (1-4)" in warnings
    assert not any(S2 in w for w in warnings)


def test_per_lookahead_entries(store: Store) -> None:
    board = build(store, "per-lookahead", "best", FLOORS)
    assert set(board.entries) == {"plan@4", "plan@9", "other@4", "other@9", "noop"}
    assert board.cells["plan@4", S1].score == pytest.approx((30 - 10) / (55 - 10))
    assert board.cells["plan@9", S2].score == pytest.approx((2 - 0) / (10 - 0))
    assert ("other@9", S1) not in board.cells
    assert board.domains["other@9", "sysadmin"].missing == 1


def test_ceiling_file(store: Store, tmp_path: Path) -> None:
    ceilings = tmp_path / "ceilings.csv"
    ceilings.write_text("domain,instance,ceiling\nsysadmin,1,100\nsysadmin,2,20\n")
    board = build(store, "best-lookahead", str(ceilings), FLOORS)
    assert board.cells["plan", S1].score == pytest.approx((55 - 10) / (100 - 10))
    assert board.cells["noop", S2].score == pytest.approx((5 - 0) / (20 - 0))
    assert board.cells["noop", E1].score is None
    assert any("elevators_inst_mdp__1: not in the ceiling file" in w for w in board.warnings)
    assert ("noop", "elevators") not in board.domains  # nothing scored there


@pytest.mark.parametrize("text, message", [
    ("domain,instance,max\nsysadmin,1,3\n", "the header must be domain,instance,ceiling"),
    ("domain,instance,ceiling\nsysadmin,one,3\n", "line 2: expected domain,integer instance,number"),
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


def test_an_instance_without_floor_is_shown_but_not_scored(store: Store) -> None:
    add(store, "plan", 4, "costly", [1.0, 2.0])
    board = build(store, "best-lookahead", "best", FLOORS)
    assert board.cells["plan", "costly"].score is None
    assert "costly: no IPPC 2011 floor, so no score" in board.warnings
    assert board.overall["plan"] == pytest.approx(0.5)  # unchanged: the unscored instance is not averaged


def test_shipped_floors() -> None:
    floors = ippc2011_floors()
    assert len(floors) == 80
    assert {d for d, _ in floors} == {"crossing_traffic", "elevators", "game_of_life", "navigation", "recon",
                                      "skill_teaching", "sysadmin", "traffic"}
    assert all(floors["recon", k] == 0.0 for k in range(1, 11))  # as documented in client/results/data/README.md


def test_csv_outputs_carry_the_board(store: Store) -> None:
    board = build(store, "best-lookahead", "best", FLOORS)
    rows = list(csv.DictReader(io.StringIO(render_instances_csv(board))))
    assert len(rows) == len(board.cells)
    for row in rows:
        cell = board.cells[row["entry"], row["name"]]
        assert float(row["mean"]) == cell.mean and int(row["episodes"]) == cell.episodes
        assert int(row["lookahead"]) == cell.lookahead and int(row["run"]) == cell.run_id
        assert (row["se"] == "") == math.isnan(cell.se)
        assert float(row["score"]) == cell.score and float(row["floor"]) == cell.floor
    domains = list(csv.DictReader(io.StringIO(render_domains_csv(board))))
    overall = {r["entry"]: float(r["score"]) for r in domains if r["domain"] == "overall"}
    assert overall == board.overall
    assert {(r["entry"], r["domain"]): int(r["missing"]) for r in domains}[("plan", "elevators")] == 1


def test_markdown_output(store: Store) -> None:
    text = render_markdown(build(store, "best-lookahead", "best", FLOORS))
    lines = text.splitlines()
    assert lines[0] == "# Leaderboard"
    summary = lines.index("## IPPC 2011 scores")
    assert lines[summary + 2] == "| entry | elevators | sysadmin | overall |"
    assert lines[summary + 4] == "| noop | 1.00 | 0.25 | 0.62 |"
    sysadmin = lines.index("## sysadmin")
    assert lines[sysadmin + 2] == "| instance | n | noop | plan | other |"
    # SE of [50, 60] is 10 / sqrt(2) / sqrt(2) = 5; of [12, 14, 16, 18] sqrt(20 / 3) / 2 = 1.29; score 5/45 = 0.11
    assert lines[sysadmin + 4] == "| 1 | 1-4 | 5.00 ± n/a (0.00) | 55.00 ± 5.00 (1.00) @9 | 15.00 ± 1.29 (0.11) @4 |"
    assert lines[sysadmin + 5] == "| 2 | 2 | 5.00 ± 1.00 (0.50) | 10.00 ± 2.00 (1.00) @4 | -5.00 ± 1.00 (0.00) @9 |"


def test_plot_and_files_are_written(store: Store, tmp_path: Path) -> None:
    board = build(store, "best-lookahead", "best", FLOORS)
    written = write_outputs(board, tmp_path / "out")
    assert sorted(p.name for p in written) == ["domains.csv", "instances.csv", "leaderboard.md", "returns.png"]
    png = (tmp_path / "out" / "returns.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000


def test_cli_leaderboard(store: Store, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = str(store.path)
    assert main(["leaderboard", "--db", db, "--runs", "--protocol", "per-lookahead", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "plan@9" in out and "wrote" in out and (tmp_path / "o" / "returns.png").exists()
    assert "unfinished" in out  # the runs table
    empty = tmp_path / "empty.sqlite"
    Store(empty).close()
    assert main(["leaderboard", "--db", str(empty)]) == 2
    assert "holds no finished episodes yet" in capsys.readouterr().err
    assert main(["leaderboard", "--db", db, "--ceiling", str(tmp_path / "nope.csv")]) == 2
    assert "--ceiling: no such file" in capsys.readouterr().err
