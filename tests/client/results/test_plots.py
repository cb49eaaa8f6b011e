"""The leaderboard plots and labels: every artist inside the figure for 1 to 20 entries, one style per entry, one
label per entry across the Markdown, the CSVs and both plots."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from client.results.entries import entry_info, run_label
from client.results.leaderboard import Leaderboard, build
from client.results.plots import YARDSTICK_COLOUR, entry_styles, returns_figure, scores_figure
from client.results.render import output_paths, render_domains_csv, render_instances_csv, render_markdown, write_outputs
from client.results.store import RunKey, Store
from tests.client.results.test_leaderboard import add

FLOORS = {("sysadmin", k): 0.0 for k in range(1, 11)} | {("recon", 1): 0.0, ("elevators", 1): -60.0,
                                                         ("elevators", 2): -60.0}

# (agent, options JSON, protocol lookahead): 20 runs of 13 families, with variants, references and a long label
RUNS = [("vbp", "{}", 4), ("vbp", "{}", 9), ("vbp", '{"preset":"paper"}', 4), ("vbp", '{"preset":"paper"}', 9),
        ("vilp", "{}", 4), ("vilp", "{}", 9), ("sogbofa", "{}", 4), ("sogbofa", "{}", 9), ("arollout", "{}", 4),
        ("arollout", "{}", 9), ("mfvi", "{}", 9), ("csvi", "{}", 9), ("thts", "{}", 9), ("exact", "{}", 0),
        ("exact", '{"lookahead":4}', 0), ("exact", '{"lookahead":9}', 0), ("noop", "{}", 0), ("random", "{}", 0),
        ("an_experimental_planner", '{"damping":0.5,"iterations":200}', 9), ("zeta", "{}", 9)]


def make_board(tmp_path: Path, n_entries: int, protocol: str = "per-lookahead", ceiling: str = "best",
               resamples: int = 50) -> Leaderboard:
    """The first ``n_entries`` of RUNS on sysadmin 1-10, recon 1 and elevators 1-2 (the exact agents refuse
    elevators 2, the last run never played sysadmin 3)."""
    with Store(tmp_path / f"plots{n_entries}.sqlite") as store:
        for k, (agent, options, lookahead) in enumerate(RUNS[:n_entries]):
            for number in range(1, 11):
                if not (k == n_entries - 1 and number == 3 and n_entries > 1):
                    add(store, agent, lookahead, f"sysadmin_inst_mdp__{number}",
                        [300.0 + 5 * k + number + e for e in range(4)], options)
            add(store, agent, lookahead, "recon_inst_mdp__1", [1.0 + 0.1 * k, 2.0], options)
            for number in (1, 2):
                if not (agent == "exact" and number == 2):
                    add(store, agent, lookahead, f"elevators_inst_mdp__{number}", [-50.0 + k, -40.0], options)
        return build(store, protocol, ceiling, floors=FLOORS, resamples=resamples, optima={("sysadmin", 1): 400.0})


def _inside(inner: object, outer: object, tolerance: float = 1.0) -> bool:
    return (inner.x0 >= outer.x0 - tolerance and inner.y0 >= outer.y0 - tolerance  # type: ignore[attr-defined]
            and inner.x1 <= outer.x1 + tolerance and inner.y1 <= outer.y1 + tolerance)  # type: ignore[attr-defined]


@pytest.mark.parametrize("n_entries", [1, pytest.param(5, marks=pytest.mark.slow),
                                       pytest.param(12, marks=pytest.mark.slow), 20])
def test_legend_labels_and_panels_stay_inside_the_figure(tmp_path: Path, n_entries: int) -> None:
    board = make_board(tmp_path, n_entries)
    returns = returns_figure(board)
    for fig in (returns, scores_figure(board)):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
        frame = fig.bbox
        for legend in fig.legends:
            assert _inside(legend.get_window_extent(renderer), frame)
        for ax in fig.axes:
            if ax.get_visible():
                assert _inside(ax.get_tightbbox(renderer), frame), ax.get_title()
        assert fig._suptitle is not None and _inside(fig._suptitle.get_window_extent(renderer), frame)
    legend = returns.legends[0]
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[:n_entries] == board.entries
    assert "IPPC 2011 floor" in labels and "exact optimum V*" in labels
    assert ("x: no episodes (refused, failed or not run)" in labels) == (n_entries > 1)


def test_a_title_too_long_for_the_figure_is_broken_between_its_parts(tmp_path: Path) -> None:
    """One short-named entry makes the narrowest figures; the best-lookahead protocol with exact ceilings and 1000
    resamples makes the longest titles (they once ran off both sides of scores.png)."""
    board = make_board(tmp_path, 1, "best-lookahead", "exact", 1000)
    for fig in (returns_figure(board), scores_figure(board)):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
        title = fig._suptitle
        assert title is not None and _inside(title.get_window_extent(renderer), fig.bbox)
        for ax in fig.axes:
            assert not ax.get_tightbbox(renderer).overlaps(title.get_window_extent(renderer))
    assert "\n" in scores_figure(board)._suptitle.get_text()      # type: ignore[union-attr]


def test_every_entry_has_its_own_style_and_no_entry_is_black(tmp_path: Path) -> None:
    board = make_board(tmp_path, 20)
    styles = entry_styles(board)
    assert len(set(styles.values())) == 20
    assert YARDSTICK_COLOUR not in {s.colour for s in styles.values()}
    assert styles["vbp@4"].colour == styles["vbp[preset=paper]@9"].colour  # one colour per family
    assert styles["vbp@4"].marker != styles["vbp[preset=paper]@4"].marker  # a marker per variant
    assert styles["vbp@9"].linestyle != styles["vbp@4"].linestyle and styles["vbp@9"].filled
    assert styles["exact"] != styles["exact@9"]


def test_one_label_per_entry_across_tables_csvs_and_plots(tmp_path: Path) -> None:
    board = make_board(tmp_path, 20)
    labels = set(board.entries)
    assert {"vbp@9", "exact@9", "exact", "vbp[preset=paper]@4",
            "an_experimental_planner[damping=0.5,iterations=200]@9"} <= labels
    markdown = render_markdown(board)
    for label in labels:
        assert f"| {label} |" in markdown
    assert "exact[lookahead" not in markdown
    assert {r["entry"] for r in csv.DictReader(io.StringIO(render_instances_csv(board)))} == labels
    assert {r["entry"] for r in csv.DictReader(io.StringIO(render_domains_csv(board)))} == labels
    legend = {t.get_text() for t in returns_figure(board).legends[0].get_texts()}
    assert labels <= legend
    ticks = {t.get_text() for t in scores_figure(board).axes[0].get_yticklabels()}
    assert ticks == labels


def test_labels_of_runs() -> None:
    assert run_label(RunKey("vbp", "{}", 9)) == "vbp@9"
    assert run_label(RunKey("exact", '{"lookahead":9}', 0)) == "exact@9"
    assert run_label(RunKey("exact", "{}", 0)) == "exact"
    assert run_label(RunKey("vbp", '{"preset":"paper"}', 4)) == "vbp[preset=paper]@4"
    assert run_label(RunKey("exact", '{"lookahead":9,"max_states":100}', 0)) == "exact[max_states=100]@9"
    merged = entry_info(RunKey("vbp", '{"preset":"paper"}', 4), merge_lookaheads=True)
    assert (merged.label, merged.lookahead, merged.is_reference) == ("vbp[preset=paper]", None, False)
    reference = entry_info(RunKey("exact", '{"lookahead":9}', 0), merge_lookaheads=True)
    assert reference.label == "exact@9" and "9-step" in (reference.reference or "")


def test_best_lookahead_files_and_per_lookahead_files_share_a_folder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    best = write_outputs(make_board(tmp_path, 5, "best-lookahead"), out, convergence=True)
    per = write_outputs(make_board(tmp_path, 5, "per-lookahead"), out, domain_order=["sysadmin", "recon"])
    assert sorted(p.name for p in best) == ["domains.csv", "instances.csv", "leaderboard.md", "returns.png",
                                            "scores.png"]
    assert per == list(output_paths(out, "per-lookahead").values())
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in best + per if p.suffix == ".png")
    assert "_per_lookahead.png" in per[3].name
    ax_titles = [ax.get_title() for ax in returns_figure(make_board(tmp_path, 1), domain_order=["sysadmin"]).axes]
    assert ax_titles[:3] == ["sysadmin", "elevators", "recon"]  # the given order, then the others by name


def test_an_entry_line_breaks_at_an_instance_it_has_no_episodes_of(tmp_path: Path) -> None:
    board = make_board(tmp_path, 2)  # the second entry never played sysadmin 3
    fig = returns_figure(board)
    panel = next(ax for ax in fig.axes if ax.get_title() == "sysadmin")
    lines = [line for line in panel.lines if line.get_linestyle() != "None"]  # the entries' lines, not the caps
    gaps = [[k for k, y in enumerate(line.get_ydata()) if y != y] for line in lines]
    assert sorted(gaps) == [[], [2]]


def test_the_lookahead_taken_is_shown_under_the_best_lookahead_protocol(tmp_path: Path) -> None:
    fig = returns_figure(make_board(tmp_path, 5, "best-lookahead"))
    panel = next(ax for ax in fig.axes if ax.get_title() == "sysadmin")
    assert {text.get_text() for text in panel.texts} >= {"9"}       # vbp and vilp took 9 (their later, higher runs)
    assert "small numbers: the lookahead taken" in fig.get_suptitle()


def test_one_instance_is_named_on_the_x_axis(tmp_path: Path) -> None:
    with Store(tmp_path / "one.sqlite") as store:
        for k, agent in enumerate(("vbp", "vilp")):
            add(store, agent, 4, "sysadmin_inst_mdp__1", [300.0 + k, 310.0 + k])
        board = build(store, "per-lookahead", floors=FLOORS, resamples=20)
    panel = next(ax for ax in returns_figure(board).axes if ax.get_title() == "sysadmin")
    assert [t.get_text() for t in panel.get_xticklabels()] == ["instance 1"]
    assert panel.get_xlabel() == "entries side by side, in leaderboard order"
