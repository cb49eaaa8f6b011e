"""Output files: a failed write leaves the previous file whole, a finished one replaces it in one rename."""

from __future__ import annotations

from pathlib import Path

import pytest

from client.files import atomic_open, atomic_path, check_target, write_text
from planner.errors import UsageError


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = write_text(tmp_path / "board.md", "old")
    with pytest.raises(RuntimeError, match="disk full"), atomic_open(target) as stream:
        stream.write("half of the new")
        raise RuntimeError("disk full")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["board.md"]


def test_a_finished_write_replaces_the_file_and_keeps_its_mode(tmp_path: Path) -> None:
    target = write_text(tmp_path / "board.md", "old")
    target.chmod(0o640)
    with atomic_path(target) as temp:
        assert temp.parent == tmp_path and temp.suffix == ".md" and target.read_text() == "old"
        temp.write_text("new")
    assert target.read_text() == "new" and target.stat().st_mode & 0o777 == 0o640
    assert write_text(tmp_path / "fresh.csv", "x").stat().st_mode & 0o777 == 0o644


def test_commit_on_error_keeps_what_was_written(tmp_path: Path) -> None:
    target = tmp_path / "t.log"
    with pytest.raises(ConnectionError), atomic_open(target, commit_on_error=True) as stream:
        stream.write("C>S t=0.0 '<session-request/>'\n")
        raise ConnectionError("server gone")
    assert target.read_text() == "C>S t=0.0 '<session-request/>'\n"


def test_targets_of_another_kind_need_force(tmp_path: Path) -> None:
    other = write_text(tmp_path / "x.npz", "not a zip")
    with pytest.raises(UsageError, match=r"-o \S+x.npz exists and is not a compiled instance; refusing"):
        check_target(other, lambda p: False, "a compiled instance")
    check_target(other, lambda p: False, "a compiled instance", force=True)
    check_target(other, lambda p: True, "a compiled instance")
    check_target(tmp_path / "new.npz", lambda p: False, "a compiled instance")
