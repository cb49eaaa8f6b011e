"""The command line's error contract: an ``IPPCError`` of any family, or an ``OSError``, is one ``ippc: error:`` line
and exit status 2 (a traceback only with ``--debug``); any other exception is a bug and propagates."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from client.commands import agents as agents_command
from client.commands.cli import main
from planner.errors import IPPCError
from tests.rddl.toy import DOMAIN, INSTANCE
from tests.server.helpers import boolean_mdp, free_port


@pytest.fixture()
def small_npz(tmp_path: Path) -> str:
    path = tmp_path / "small.npz"
    boolean_mdp(seed=1, n=3, horizon=4).save(path)
    return str(path)


def error_line(capsys: pytest.CaptureFixture[str], argv: list[str], status: int = 2) -> str:
    """Run ``ippc ARGV`` in process; check the exit status and that stderr is exactly one ``ippc: error:`` line."""
    assert main(argv) == status
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ippc: error: "), err
    return lines[0]


def test_rddl_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    domain, instance = tmp_path / "domain.rddl", tmp_path / "instance.rddl"
    domain.write_text(DOMAIN.replace("cpfs", "cpfs cpfs"))
    instance.write_text(INSTANCE)
    assert main(["compile", str(domain), str(instance)]) == 2
    err = capsys.readouterr().err
    # an RDDL error is one line naming file and line, followed by the offending fragment (indented)
    assert err.startswith(f"ippc: error: {domain}:") and "syntax error" in err.splitlines()[0]
    assert all(line.startswith("    ") for line in err.splitlines()[1:])


def test_unknown_instance(capsys: pytest.CaptureFixture[str]) -> None:
    assert "unknown instance 'sysadmin_inst_mdp__99'" in error_line(capsys, ["compile", "sysadmin_inst_mdp__99"])


def test_damaged_mdp_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert "not a FactoredMDP file" in error_line(capsys, ["simulate", str(bad)])


def test_agent_error(small_npz: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert "unknown agent 'nobody'" in error_line(capsys, ["plan", small_npz, "--agent", "nobody"])
    assert "noop" in error_line(capsys, ["plan", small_npz, "--agent", "noop", "--option", "depth=3"])


def test_usage_errors(small_npz: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "--episodes must be at least 1" in error_line(capsys, ["simulate", small_npz, "--episodes", "0"])
    assert "expected KEY=VALUE" in error_line(capsys, ["simulate", small_npz, "--option", "novalue"])
    assert "non-negative integer" in error_line(capsys, ["simulate", small_npz, "--seed", "-1"])
    line = error_line(capsys, ["evaluate", "--instances", "sysadmin:11", "--db", str(tmp_path / "x.sqlite"), "--local"])
    assert "sysadmin has no instance 11" in line and not (tmp_path / "x.sqlite").exists()


def test_config_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "bad.json5"
    config.write_text("{ plugins: { ippc: { workers: 'many' } } }")
    assert "workers must be a positive integer" in error_line(capsys, ["serve", "--config", str(config)])


def test_store_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"garbage, not a database" * 100)
    assert "not an SQLite results store" in error_line(capsys, ["replay", "--db", str(bad), "--run", "1"])


def test_no_planner_daemon(small_npz: str, capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    line = error_line(capsys, ["play", small_npz, "--endpoint", endpoint, "--timeout", "0.5", "--episodes", "1"])
    assert f"cannot connect to a planner daemon or router at {endpoint}" in line


def test_competition_connect_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    """A session that could not be played is a failed run (status 1), still reported on one line."""
    line = error_line(capsys, ["compete", "--server", f"127.0.0.1:{free_port()}", "--instance", "sysadmin_inst_mdp__1",
                               "--local", "--agent", "noop", "--connect-timeout", "0.2"], status=1)
    assert "ConnectError: cannot connect" in line


def test_os_error_names_the_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "no" / "such" / "dir" / "transcript.log"
    line = error_line(capsys, ["compete", "--server", "127.0.0.1:1", "--instance", "sysadmin_inst_mdp__1", "--local",
                               "--agent", "noop", "--transcript", str(missing)])
    assert line == f"ippc: error: {missing}: No such file or directory"


def _make_agents_command_raise(monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    """``ippc agents`` raises ``exc`` (commands are registered on each ``main`` call, so the patch is seen)."""
    def fail(args: argparse.Namespace) -> int:
        raise exc

    monkeypatch.setattr(agents_command, "run_agents", fail)


def test_debug_shows_the_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    _make_agents_command_raise(monkeypatch, IPPCError("a user error"))
    with pytest.raises(IPPCError, match="a user error"):
        main(["--debug", "agents"])


def test_other_exceptions_are_bugs_and_propagate(monkeypatch: pytest.MonkeyPatch) -> None:
    _make_agents_command_raise(monkeypatch, ValueError("a bug"))
    with pytest.raises(ValueError, match="a bug"):
        main(["agents"])
