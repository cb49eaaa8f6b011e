"""A change of an agent's defaults: a stored run is never continued under the new meaning of its name; ``ippc runs``
shows how stored configs differ from today's defaults, and ``--relabel`` renames the runs so that naming the old
values with ``--option`` continues them."""

from __future__ import annotations

from pathlib import Path

import pytest

from client.commands.cli import main
from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Option
from tests.client.results.eval_fixtures import GreedyLookaheadAgent, save_costly


@pytest.fixture
def evaluation(tmp_path: Path, test_agents: None) -> list[str]:
    """``ippc evaluate`` of test_lookahead at lookahead 4, two episodes, into a new store."""
    npz = save_costly(tmp_path, horizon=6)
    return ["evaluate", "--agents", "test_lookahead", "--instances", str(npz), "--lookahead", "4", "--episodes", "2",
            "--db", str(tmp_path / "r.sqlite"), "--local", "--no-progress"]


def change_the_default_bias(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(GreedyLookaheadAgent, "options",
                        (SEED_OPTION, LOOKAHEAD_OPTION, Option("bias", float, 0.5, "unused knob, new default")))


def test_changed_defaults_are_refused_then_relabelled_and_continued(
        evaluation: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "r.sqlite"
    assert main(evaluation) == 0
    change_the_default_bias(monkeypatch)
    capsys.readouterr()
    assert main(evaluation) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"ippc: error: run 1 of {db} (test_lookahead, lookahead 4) was played with bias=0.0, but "
                          "the same options now mean bias=0.5 (a default changed)")
    assert "then evaluate with --option test_lookahead.bias=0.0; or evaluate into another --db" in err

    assert main(["runs", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert "differs from today's defaults in bias=0.0 (default 0.5)" in out
    assert "named test_lookahead[bias=0.0] by today's defaults" in out

    assert main(["runs", "--db", str(db), "--relabel"]) == 0
    out = capsys.readouterr().out
    assert "run 1: test_lookahead -> test_lookahead[bias=0.0]" in out and "relabelled 1 run in" in out
    assert main(["runs", "--db", str(db), "--relabel"]) == 0
    assert "nothing changed" in capsys.readouterr().out

    assert main([*evaluation, "--option", "test_lookahead.bias=0.0"]) == 0
    captured = capsys.readouterr()
    assert "2 planned, 2 already stored, 0 to play" in captured.err  # the old run, continued


def test_relabelling_refuses_to_merge_two_runs(evaluation: list[str], tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Naming the old value before relabelling makes a second run of the same configuration: relabel then refuses
    (it would give both one name) and changes nothing."""
    db = tmp_path / "r.sqlite"
    assert main(evaluation) == 0
    change_the_default_bias(monkeypatch)
    assert main([*evaluation, "--option", "test_lookahead.bias=0.0"]) == 0
    capsys.readouterr()
    assert main(["runs", "--db", str(db), "--relabel"]) == 2
    err = capsys.readouterr().err
    assert err == ("ippc: error: relabelling refused, nothing changed: runs 1, 2 would all be named "
                   "test_lookahead[bias=0.0] (lookahead 4). These runs hold the same configuration under different "
                   "names; keep them in separate stores\n")
    assert main(["runs", "--db", str(db)]) == 0
    assert "named test_lookahead[bias=0.0] by today's defaults" in capsys.readouterr().out  # still the old name
