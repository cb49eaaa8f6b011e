"""Daemon settings: the JSON5 file (zenoh's part and plugins/ippc), command-line overrides, bad values."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from server.config import ConfigError, DaemonSettings, check_planner_id, key_of, load_config
from tests.server.helpers import ROOT


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_file_settings_and_zenoh_part(tmp_path: Path) -> None:
    cfg_file = write(tmp_path / "d.json5", """{
      // a comment: this is JSON5
      mode: "peer",
      listen: { endpoints: ["tcp/127.0.0.1:7999"] },
      plugins: { ippc: { agent: "random", options: { seed: 3 }, workers: 3, session_ttl: 60, planner_id: "p-1" } },
    }""")
    cfg, settings = load_config(cfg_file)
    assert settings.agent == "random" and settings.options == {"seed": 3} and settings.workers == 3
    assert settings.session_ttl == 60 and settings.planner_id == "p-1"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"


def test_a_file_without_daemon_settings_gets_the_defaults(tmp_path: Path) -> None:
    cfg, settings = load_config(write(tmp_path / "z.json5", '{mode: "client", connect: {endpoints: ["tcp/h:1"]}}'))
    assert settings.agent == "vbp" and settings.workers == 1
    assert json.loads(cfg.get_json("listen/endpoints")) == []


def test_defaults_listen_on_loopback_without_scouting() -> None:
    cfg, settings = load_config(None)
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert settings.agent == "vbp" and settings.workers == 1
    check_planner_id(settings.planner_id)
    client, _ = load_config(None, connect=["tcp/10.0.0.1:7447"], mode="client")
    assert json.loads(client.get_json("listen/endpoints")) == []
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert key_of("p1", "rpc") == "ippc/planner/p1/rpc"


def test_limits_and_quotas_from_the_file(tmp_path: Path) -> None:
    _, settings = load_config(write(tmp_path / "l.json5", """{plugins: {ippc: {
      workers: 4, client_workers: 0, compile_max_objects: 50, option_ceilings: {iterations: 100, rollouts: 9}}}}"""))
    assert settings.compile_max_objects == 50 and settings.workers_per_client == 3     # all workers but one
    assert settings.option_ceilings["iterations"] == 100 and settings.option_ceilings["rollouts"] == 9
    assert settings.option_ceilings["max_states"] == DaemonSettings().option_ceilings["max_states"]  # defaults kept
    assert DaemonSettings(workers=1).workers_per_client == 1
    assert DaemonSettings(workers=4, client_workers=9).workers_per_client == 4


def test_command_line_overrides(tmp_path: Path) -> None:
    base = DaemonSettings(planner_id="a", agent="vbp", options={"lookahead": 9, "damping": 0.5})
    same = base.with_overrides(agent="vbp", options={"lookahead": 4}, workers=None)
    assert same.options == {"lookahead": 4, "damping": 0.5} and same.workers == 1
    other = base.with_overrides(agent="random")
    assert other.agent == "random" and other.options == {}        # vbp's options do not follow another agent
    assert base.with_overrides(planner_id="b").planner_id == "b"


@pytest.mark.parametrize(("body", "match"), [
    ('{plugins: {ippc: {agnt: "vbp"}}}', "unknown setting.*agnt under plugins/ippc"),
    ('{plugins: {ippc: {workers: 0}}}', "setting workers must be a positive integer, got 0"),
    ('{plugins: {ippc: {workers: "2"}}}', "setting workers must be a positive integer, got '2'"),
    ('{plugins: {ippc: {margin: 1.5}}}', r"setting margin must be a fraction in \[0, 1\), got 1.5"),
    ('{plugins: {ippc: {session_ttl: -1}}}', "setting session_ttl must be a positive number of seconds"),
    ('{plugins: {ippc: {planner_id: "a/b"}}}', "planner id 'a/b' must be 1-64 characters"),
    ('{plugins: {ippc: {mdp_files: ["/no/such.npz"]}}}', "mdp_files: /no/such.npz does not exist"),
    ('{plugins: {ippc: {agents: {x: "nocolon"}}}}', "setting agents must map names to 'module:Class'"),
    ('{plugins: {ippc: [1]}}', r"bad.json5: plugins.ippc must be object$"),
    ('{mode: "peer", lisen: {}}', "unknown field `lisen`"),
    ('{plugins: {ippc: {client_workers: -1}}}', "setting client_workers must be an integer >= 0, got -1"),
    ('{plugins: {ippc: {compile_seconds: 0}}}', "setting compile_seconds must be a positive number of seconds"),
    ('{plugins: {ippc: {client_sessions: 0}}}', "setting client_sessions must be a positive integer"),
    ('{plugins: {ippc: {option_ceilings: {iterations: "many"}}}}', "setting option_ceilings must map option names"),
])
def test_bad_files_name_the_key(tmp_path: Path, body: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(write(tmp_path / "bad.json5", body))


def test_missing_file_and_bad_mode(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file .*nope.json5 does not exist"):
        load_config(tmp_path / "nope.json5")
    with pytest.raises(ConfigError, match="mode 'bridge' is not one of peer, client, router"):
        load_config(None, mode="bridge")


def test_serve_reports_bad_settings_as_one_line(tmp_path: Path) -> None:
    bad = write(tmp_path / "bad.json5", '{plugins: {ippc: {workers: 0}}}')
    out = subprocess.run([sys.executable, "-m", "client", "serve", "--config", str(bad)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == "ippc: error: setting workers must be a positive integer, got 0"
    unknown = subprocess.run([sys.executable, "-m", "client", "serve", "--agent", "nobody"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2 and "unknown agent 'nobody'" in unknown.stderr


def test_serve_on_a_busy_port_is_one_clear_error(tmp_path: Path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "client", "serve", "--agent", "noop", "--listen",
                              f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.startswith("ippc: error: cannot start the daemon's zenoh session: Can not create a new TCP")
    assert ".rs:" not in out.stderr


def test_serve_names_a_bad_log_file_or_mdp_file(tmp_path: Path) -> None:
    (tmp_path / "bad.npz").write_text("not a zip")
    for args, message in [
        (["--log-file", str(tmp_path / "missing" / "x.log")], "ippc: error: cannot open the log file "),
        (["--mdp", str(tmp_path / "bad.npz")], f"ippc: error: {tmp_path / 'bad.npz'}: not a FactoredMDP file"),
    ]:
        out = subprocess.run([sys.executable, "-m", "client", "serve", "--agent", "noop", *args], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and out.stderr.startswith(message), out.stderr


def test_zenoh_drops_oversized_requests_after_the_files_own_limits(tmp_path: Path) -> None:
    import zenoh

    from server.daemon import limit_message_sizes

    cfg = zenoh.Config()
    limit_message_sizes(cfg, 2**21)
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == 2**23
    [ours] = json.loads(cfg.get_json("low_pass_filter"))
    assert (ours["flows"], ours["messages"], ours["key_exprs"], ours["size_limit"]) == (
        ["ingress"], ["query"], ["ippc/planner/**"], 2**23)
    cfg = zenoh.Config.from_json5('{transport: {link: {rx: {max_message_size: 5000000}}}, low_pass_filter: '
                                  '[{id: "site", messages: ["put"], key_exprs: ["a/**"], size_limit: 10}]}')
    limit_message_sizes(cfg, 10)                       # the file's receive limit stays; ours is at least 1 MiB
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == 5000000
    assert [(f["id"], f["size_limit"]) for f in json.loads(cfg.get_json("low_pass_filter"))] == [
        ("site", 10), ("ippc-requests", 2**20)]


def test_request_keys_name_a_peer_in_one_chunk_without_wildcards() -> None:
    from server.config import identity_of_key, rpc_key

    assert rpc_key("p1") == "ippc/planner/p1/rpc" and rpc_key("p1", "alice@site") == "ippc/planner/p1/rpc/alice@site"
    assert identity_of_key("ippc/planner/p1/rpc/alice@site") == "alice@site"
    assert identity_of_key("ippc/planner/*/rpc/alice") == "alice"          # a query for every planner, as alice
    for key in ("ippc/planner/p1/rpc", "ippc/planner/p1/rpc/*", "ippc/planner/p1/rpc/**", "ippc/planner/p1/rpc/a$*",
                "ippc/planner/p1/rpc/a/b", "other/planner/p1/rpc/alice", "ippc/planner/p1/alive/alice"):
        assert identity_of_key(key) is None, key
    with pytest.raises(ConfigError, match="client identity"):
        rpc_key("p1", "a/b")


def test_a_client_names_its_identity_from_its_zenoh_config(tmp_path: Path) -> None:
    import zenoh

    from client.daemon.session import peer_identity

    assert peer_identity(zenoh.Config()) is None
    user = '{transport: {auth: {usrpwd: {user: "alice", password: "pw"}}}'
    assert peer_identity(zenoh.Config.from_json5(user + "}")) == "alice"
    assert peer_identity(zenoh.Config.from_json5(user + ', plugins: {ippc: {identity: "lab-1"}}}')) == "lab-1"
    with pytest.raises(ConfigError, match="plugins/ippc/identity"):
        peer_identity(zenoh.Config.from_json5('{plugins: {ippc: {identity: "a b"}}}'))
