"""The security examples of server/examples on loopback: TLS, user/password, access control.

Test certificates are generated here with the ``openssl`` command line (skipped where it is missing).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from client.daemon.session import PlannerError, PlannerSession, PlannerUnavailable, discover_planners
from tests.server.helpers import ROOT, Proc, boolean_mdp, free_port, start_daemon, wait_for_planners

EXAMPLES = ROOT / "server" / "examples"


def make_certificates(certs: Path) -> None:
    """A throw-away CA and a server certificate for ``localhost`` signed by it (ECDSA P-256)."""
    certs.mkdir()

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=certs, check=True, capture_output=True, timeout=60)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=ippc-test-ca")
    run("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (certs / "ext.cnf").write_text("subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "server.pem", "-days", "2", "-extfile", "ext.cnf")


@pytest.fixture()
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A copy of the examples, the current directory of the daemon and of the clients (relative paths)."""
    for item in EXAMPLES.iterdir():
        shutil.copy(item, tmp_path / item.name)
    boolean_mdp(seed=5, n=4, n_actions=3, horizon=4).save(tmp_path / "mdp.npz")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def serve_example(workdir: Path, config: str, endpoint: str) -> Proc:
    return start_daemon(workdir, "--config", config, "--agent", "noop", "--listen", endpoint,
                        "--planner-id", "secure", "--mdp", "mdp.npz", cwd=workdir)


def one_step(endpoint: str, zenoh_config: str | None, timeout: float = 8.0) -> int:
    with PlannerSession(endpoint=endpoint, instance="random_factored", agent=None, timeout=timeout,
                        zenoh_config=zenoh_config) as s:
        s.start_episode(0)
        return s.act(0, [0] * len(s.state_names), s.horizon).action_index


@pytest.fixture()
def tls_daemon(workdir: Path) -> Iterator[int]:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make test certificates")
    make_certificates(workdir / "certs")
    port = free_port()
    with serve_example(workdir, "tls-daemon.json5", f"tls/127.0.0.1:{port}"):
        yield port


def test_tls_daemon_serves_clients_that_trust_its_ca(tls_daemon: int) -> None:
    assert one_step(f"tls/localhost:{tls_daemon}", "tls-client.json5") == 0


def test_tls_daemon_refuses_clients_without_the_ca_or_without_tls(tls_daemon: int, workdir: Path) -> None:
    (workdir / "no-ca.json5").write_text('{mode: "client"}')
    with pytest.raises(PlannerUnavailable, match="cannot connect"):
        one_step(f"tls/localhost:{tls_daemon}", "no-ca.json5", timeout=2.0)
    with pytest.raises(PlannerUnavailable):
        one_step(f"tcp/127.0.0.1:{tls_daemon}", None, timeout=2.0)


def test_user_password_and_access_control_refuse_unauthorized_clients(workdir: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    (workdir / "wrong.json5").write_text(
        '{mode: "client", transport: {auth: {usrpwd: {user: "alice", password: "guess"}}}}')
    (workdir / "mallory.json5").write_text(
        '{mode: "client", transport: {auth: {usrpwd: {user: "mallory", password: "mallory-secret"}}}}')
    with serve_example(workdir, "usrpwd-daemon.json5", endpoint):
        assert one_step(endpoint, "usrpwd-client.json5") == 0                      # alice is allowed
        with pytest.raises(PlannerUnavailable, match="cannot connect"):
            one_step(endpoint, "wrong.json5", timeout=2.0)                          # wrong password: no session
        with pytest.raises(PlannerUnavailable, match="cannot connect"):
            one_step(endpoint, None, timeout=2.0)                                   # no credentials at all
        # mallory logs in, but access control hides the planner and drops her queries
        assert discover_planners(endpoint, timeout=2.0, zenoh_config="mallory.json5") == []
        with pytest.raises(PlannerUnavailable, match="no answer from planner secure"):
            with PlannerSession(endpoint=endpoint, instance="random_factored", planner_id="secure", timeout=2.0,
                                zenoh_config="mallory.json5"):
                pass
        assert wait_for_planners(endpoint, ["secure"], timeout=2.0, zenoh_config="usrpwd-client.json5") == ["secure"]


def test_quotas_count_per_user_whatever_names_its_programs_claim(workdir: Path) -> None:
    """identity-daemon.json5: access control lets each user query only ippc/planner/<id>/rpc/<user>, and the daemon
    takes the client from that key: two sessions of alice under different client names share her quota (one
    session here), mallory has her own, and neither can send on the other's key or on the plain one."""
    text = (workdir / "identity-daemon.json5").read_text()
    assert "client_sessions: 8" in text
    (workdir / "identity-daemon.json5").write_text(text.replace("client_sessions: 8", "client_sessions: 1"))
    (workdir / "mallory.json5").write_text(
        '{mode: "client", transport: {auth: {usrpwd: {user: "mallory", password: "mallory-secret"}}}}')
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def open_as(config: str, name: str, **kwargs: Any) -> PlannerSession:
        return PlannerSession(endpoint=endpoint, instance="random_factored", agent=None, planner_id="secure",
                              zenoh_config=config, client_name=name, **{"timeout": 8.0, **kwargs})

    with serve_example(workdir, "identity-daemon.json5", endpoint) as daemon:
        with open_as("usrpwd-client.json5", "first-program") as first:
            assert first.identity == "alice"
            with pytest.raises(PlannerError, match="client 'alice' already has 1 sessions") as refused:
                open_as("usrpwd-client.json5", "second-program")
            assert refused.value.reason == "busy"
            with open_as("mallory.json5", "first-program") as other:            # her own quota
                first.start_episode(0)
                other.start_episode(0)
            opened = daemon.events("open")
            assert sorted(e["client"] for e in opened) == ["alice", "mallory"]
        import zenoh

        from client.daemon.session import client_config

        zs = zenoh.open(client_config(endpoint, 8.0, "mallory.json5"))
        try:
            for key in ("ippc/planner/secure/rpc/alice", "ippc/planner/secure/rpc"):
                replies = zs.get(key, payload=b'{"schema": 2, "type": "status"}', timeout=2)
                assert all(r.ok is None for r in replies), key
        finally:
            zs.close()
