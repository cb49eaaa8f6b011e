"""``ippc host``'s bad input is one ``ippc: error:`` line (status 2), found before anything listens: an unknown
instance, a bad or busy --listen address, a store that cannot be written, bad counts and limits."""

from __future__ import annotations

import select
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.client.commands.test_cli_errors import error_line
from tests.client.rddlsim.hosting import WAIT, RawClient, running_host, session_request
from tests.client.readonly import read_only_directory


def host(db: Path, *extra: str) -> list[str]:
    return ["host", "--instances", "sysadmin:1", "--db", str(db), "--listen", "127.0.0.1:0", *extra]


@pytest.mark.parametrize(("change", "message"), [
    (["--instances", "sysadmin:11"], "sysadmin has no instance 11"),
    (["--instances", "nope_inst_mdp__1"], "an unknown domain or instance"),
    (["--listen", "nowhere"], "--listen 'nowhere' is not HOST:PORT"),
    (["--listen", "127.0.0.1:70000"], "is not HOST:PORT"),
    (["--listen", "192.0.2.77:2323"], "cannot listen on 192.0.2.77:2323"),  # not an address of this machine
    (["--rounds", "0"], "--rounds must be at least 1"),
    (["--time-limit", "0"], "--time-limit must be positive"),
    (["--seed", "-1"], "--seed must be a non-negative integer"),
])
def test_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], change: list[str], message: str) -> None:
    assert message in error_line(capsys, [*host(tmp_path / "h.sqlite"), *change])


def test_a_busy_port(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        line = error_line(capsys, [*host(tmp_path / "h.sqlite"), "--listen", f"127.0.0.1:{port}"])
    assert f"cannot listen on 127.0.0.1:{port}" in line and "in use" in line


def test_a_store_that_cannot_be_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "does not exist" in error_line(capsys, host(tmp_path / "missing" / "h.sqlite"))
    assert "is a directory" in error_line(capsys, host(tmp_path))
    (tmp_path / "notes.txt").write_text("not a store")
    assert "not an SQLite results store" in error_line(capsys, host(tmp_path / "notes.txt"))
    assert (tmp_path / "notes.txt").read_text() == "not a store"
    (tmp_path / "ro").mkdir()
    with read_only_directory(tmp_path / "ro", tmp_path / "ro-view") as ro:
        assert "read-only" in error_line(capsys, host(ro / "h.sqlite"))


def test_one_host_per_store(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with running_host(tmp_path / "h.sqlite", ["sysadmin_inst_mdp__1"]):
        assert "another ippc host (pid " in error_line(capsys, host(tmp_path / "h.sqlite"))
    with running_host(tmp_path / "h.sqlite", ["sysadmin_inst_mdp__1"]):  # free again once it closed
        pass


def test_the_command_serves_and_reports_where(tmp_path: Path) -> None:
    """The real command line in a process of its own: it says where it listens, serves, and stops on SIGTERM."""
    process = subprocess.Popen([sys.executable, "-m", "client", *host(tmp_path / "h.sqlite", "--rounds", "1")],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert process.stdout is not None
        line = ""
        while not line.startswith("ippc host: serving"):
            ready, _, _ = select.select([process.stdout], [], [], WAIT)
            assert ready, f"ippc host printed nothing within {WAIT} s"
            line = process.stdout.readline()
            assert line, "ippc host exited"
        assert line.startswith("ippc host: serving 1 instance(s), 1 rounds of 36 s per session, on 127.0.0.1:")
        port = int(line.split("127.0.0.1:")[1].split(";")[0])
        raw = RawClient(("127.0.0.1", port))
        raw.send(session_request("sysadmin_inst_mdp__1", "cli"))
        init = raw.receive_xml()
        assert init.tag == "session-init" and init.findtext("time-allowed") == "36000.0"
        process.terminate()  # SIGTERM: the session in play is ended, the server exits cleanly
        assert raw.closed_by_server()
        assert process.wait(WAIT) == 0
        raw.close()
    finally:
        process.kill()
        process.wait(WAIT)
