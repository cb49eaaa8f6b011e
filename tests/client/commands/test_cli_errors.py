"""The command line's error contract: an ``IPPCError`` of any family, or an ``OSError``, is one ``ippc: error:`` line
and exit status 2 (a traceback only with ``--debug``); any other exception is a bug and propagates."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from client.commands import agents as agents_command
from client.commands.cli import main
from planner.errors import IPPCError
from planner.mdp import FactoredMDP
from tests.client.readonly import read_only_directory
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


def test_competition_server_that_cannot_be_reached_is_a_user_error(capsys: pytest.CaptureFixture[str]) -> None:
    """No session was opened: a wrong address is a user error (status 2) like any other, on one line."""
    port = free_port()
    line = error_line(capsys, ["compete", "--server", f"127.0.0.1:{port}", "--instance", "sysadmin_inst_mdp__1",
                               "--local", "--agent", "noop", "--connect-timeout", "0.2"])
    assert line.startswith(f"ippc: error: cannot connect to 127.0.0.1:{port} within 0.2 s")


def test_os_error_names_the_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "no" / "such" / "dir" / "transcript.log"
    line = error_line(capsys, ["compete", "--server", "127.0.0.1:1", "--instance", "sysadmin_inst_mdp__1", "--local",
                               "--agent", "noop", "--transcript", str(missing)])
    assert line == f"ippc: error: --transcript {missing}: the directory {missing.parent} does not exist"
    (tmp_path / "afile").write_text("")
    line = error_line(capsys, ["compile", "sysadmin_inst_mdp__1", "-o", str(tmp_path / "afile" / "x.npz")])
    assert line == f"ippc: error: -o {tmp_path / 'afile' / 'x.npz'}: the directory {tmp_path / 'afile'} is not a " \
                   "directory"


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


# ---------------------------------------------------------------------------------------- issue 14, the CLI cases
def test_outputs_that_are_directories_or_in_missing_directories(tmp_path: Path, small_npz: str,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    store = _small_store(tmp_path, capsys)
    assert "is a directory; give a file name" in error_line(capsys, ["compile", "sysadmin_inst_mdp__1", "-o",
                                                                     str(tmp_path)])
    missing = tmp_path / "no" / "x.npz"
    assert f"-o {missing}: the directory {missing.parent} does not exist" in error_line(
        capsys, ["compile", "sysadmin_inst_mdp__1", "-o", str(missing)])
    (tmp_path / "afile").write_text("mine")
    assert f"--out {tmp_path / 'afile'} is a file; give a directory" in error_line(
        capsys, ["leaderboard", "--db", str(store), "--out", str(tmp_path / "afile")])
    compete = ["compete", "--server", "127.0.0.1:1", "--instance", "sysadmin_inst_mdp__1", "--local", "--agent",
               "noop", "--transcript"]
    assert f"--transcript {tmp_path} is a directory" in error_line(capsys, [*compete, str(tmp_path)])
    assert (tmp_path / "afile").read_text() == "mine"


def test_outputs_in_a_read_only_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = _small_store(tmp_path, capsys)
    (tmp_path / "ro").mkdir()
    with read_only_directory(tmp_path / "ro", tmp_path / "ro-view") as ro:
        for argv, target in ((["compile", "sysadmin_inst_mdp__1", "-o"], ro / "x.npz"),
                             (["leaderboard", "--db", str(store), "--out"], ro / "board"),
                             (["compete", "--server", "127.0.0.1:1", "--instance", "sysadmin_inst_mdp__1", "--local",
                               "--agent", "noop", "--connect-timeout", "0.1", "--transcript"], ro / "t.log")):
            line = error_line(capsys, [*argv, str(target)])
            assert line.startswith(f"ippc: error: {target}") and re.search("Read-only|Permission denied", line)
        assert list(ro.iterdir()) == []


def test_a_read_only_store_is_read_and_refuses_writes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = _small_store(tmp_path / "published", capsys)
    with read_only_directory(store.parent, tmp_path / "media") as media:
        ro_store = media / store.name
        for argv in (["leaderboard", "--db", str(ro_store)], ["replay", "--db", str(ro_store), "--run", "1"],
                     ["runs", "--db", str(ro_store)]):
            assert main(argv) == 0, argv
            assert capsys.readouterr().err == ""
        line = error_line(capsys, ["evaluate", "--agents", "noop", "--instances", "sysadmin:1", "--episodes", "3",
                                   "--db", str(ro_store), "--local", "--no-progress"])
        assert f"cannot write to results store {ro_store}: its directory {media} is read-only" in line


def test_missing_directory_missing_store_and_non_store_files(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    nodir = tmp_path / "nodir" / "s.sqlite"
    assert error_line(capsys, ["leaderboard", "--db", str(nodir)]) == \
        f"ippc: error: results store {nodir}: the directory {nodir.parent} does not exist"
    assert error_line(capsys, ["evaluate", "--agents", "noop", "--instances", "sysadmin:1", "--episodes", "1",
                               "--db", str(nodir), "--local", "--no-progress"]) == \
        f"ippc: error: results store {nodir}: the directory {nodir.parent} does not exist"
    missing = tmp_path / "missing.sqlite"
    assert error_line(capsys, ["replay", "--db", str(missing), "--run", "1"]) == \
        f"ippc: error: results store {missing} does not exist"
    text = tmp_path / "notes.txt"
    text.write_text("my notes\n" * 200)
    assert "notes.txt is not an SQLite results store" in error_line(capsys, ["leaderboard", "--db", str(text)])
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    assert "empty.sqlite is an empty file, not an ippc results store" in error_line(
        capsys, ["replay", "--db", str(empty), "--run", "1"])
    assert not nodir.parent.exists() and not missing.exists() and empty.stat().st_size == 0


@pytest.mark.parametrize("command", ["serve", "router"])
def test_garbage_endpoints_are_refused_before_zenoh_parses_them(command: str,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    line = error_line(capsys, [command, "--listen", "garbage!!"])
    assert line == ("ippc: error: listen endpoint 'garbage!!' is not a Zenoh endpoint: expected PROTOCOL/ADDRESS "
                    "such as tcp/127.0.0.1:7447 (protocols: tcp, udp, tls, quic, ws, unixsock-stream, unixpipe, "
                    "vsock, serial)")
    assert "tcp/127.0.0.1:99999" in error_line(capsys, [command, "--listen", "tcp/127.0.0.1:99999"])


def test_negative_timeouts_and_counts_are_refused_before_anything_starts(tmp_path: Path, small_npz: str,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "new.sqlite"
    assert error_line(capsys, ["planners", "--timeout", "-1"]) == "ippc: error: --timeout must be positive, got -1"
    assert error_line(capsys, ["play", small_npz, "--timeout", "-1"]) == \
        "ippc: error: --timeout must be positive, got -1"
    assert error_line(capsys, ["evaluate", "--agents", "noop", "--instances", small_npz, "--db", str(db),
                               "--timeout", "-1"]) == "ippc: error: --timeout must be positive, got -1"
    assert error_line(capsys, ["evaluate", "--agents", "noop", "--instances", small_npz, "--db", str(db),
                               "--episodes", "0", "--local"]) == "ippc: error: --episodes must be at least 1, got 0"
    assert not db.exists()  # checked before the store is created


def test_bad_default_options_of_the_daemon_fail_before_ready() -> None:
    """``serve --option iterations=abc`` used to report READY and fail every session later."""
    result = subprocess.run([sys.executable, "-m", "client", "serve", "--option", "iterations=abc", "--listen",
                             f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "READY" not in result.stdout
    assert result.stderr == "ippc: error: option iterations: 'abc' is not a valid int\n"


def test_a_lookahead_longer_than_the_horizon_is_refused(small_npz: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Planners truncate the lookahead to the steps left: a longer one is refused, naming the horizon."""
    line = error_line(capsys, ["plan", small_npz, "--agent", "arollout", "--lookahead", "10000"])
    assert line.endswith("--lookahead 10000 is longer than the horizon of random_factored (4 decisions); "
                         "give at most 4")
    assert "give at most 4" in error_line(capsys, ["simulate", small_npz, "--agent", "arollout", "--lookahead", "5"])
    assert "--steps-left must be between 1 and the horizon" in error_line(
        capsys, ["plan", small_npz, "--agent", "arollout", "--steps-left", "9"])


def test_binary_rddl_is_named_and_never_echoed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    binary = tmp_path / "domain.rddl"
    binary.write_bytes(b"domain x {\n\x7fELF\x00\x00\x01\x02\xff\xfe binary\n")
    (tmp_path / "instance.rddl").write_text(INSTANCE)
    assert main(["compile", str(binary), str(tmp_path / "instance.rddl")]) == 2
    err = capsys.readouterr().err
    assert err == f"ippc: error: {binary}:2: binary data (a NUL byte), not RDDL text: is this the right file?\n"
    control = tmp_path / "control.rddl"
    control.write_bytes(b"domain x { \x01\x1b[31m }\n")
    assert main(["compile", str(control), str(tmp_path / "instance.rddl")]) == 2
    err = capsys.readouterr().err
    assert "illegal character '\\x01'" in err and "\\x1b[31m" in err and "\x1b" not in err


def test_compile_never_replaces_a_file_of_another_kind(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = _small_store(tmp_path, capsys)
    before = store.read_bytes()
    # the case: a results store was overwritten with a zip
    assert f"-o {store} exists and is not a compiled instance (.npz); refusing to replace it" in error_line(
        capsys, ["compile", "sysadmin_inst_mdp__1", "-o", str(store)])
    assert f"-o {tmp_path / 'new.sqlite'}: the file name must end in .npz" in error_line(
        capsys, ["compile", "sysadmin_inst_mdp__1", "-o", str(tmp_path / "new.sqlite")])
    disguised = tmp_path / "results.npz"
    disguised.write_bytes(before)
    assert f"-o {disguised} exists and is not a compiled instance (.npz); refusing to replace it" in error_line(
        capsys, ["compile", "sysadmin_inst_mdp__1", "-o", str(disguised)])
    assert store.read_bytes() == before and disguised.read_bytes() == before
    assert main(["compile", "sysadmin_inst_mdp__1", "-o", str(disguised), "--force"]) == 0
    assert main(["compile", "sysadmin_inst_mdp__2", "-o", str(disguised)]) == 0  # a compiled instance: replaced
    capsys.readouterr()
    assert FactoredMDP.load(disguised).name == "sysadmin_inst_mdp__2"
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file is left


def test_transcripts_never_replace_other_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    line = error_line(capsys, ["compete", "--server", "127.0.0.1:1", "--instance", "sysadmin_inst_mdp__1", "--local",
                               "--agent", "noop", "--transcript", str(notes)])
    assert f"--transcript {notes} exists and is not a transcript; refusing to replace it" in line
    assert notes.read_text() == "my notes"


def _small_store(directory: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    """A results store with one noop run of 2 episodes on sysadmin 1."""
    directory.mkdir(parents=True, exist_ok=True)
    db = directory / "results.sqlite"
    assert main(["evaluate", "--agents", "noop", "--instances", "sysadmin:1", "--episodes", "2", "--db", str(db),
                 "--local", "--no-progress"]) == 0
    capsys.readouterr()
    return db
