"""docker/ without a Docker engine: the compose structure, the files and commands it references, the configs (parsed
by zenoh), and the same topology run on loopback with the shipped configs and certificates made by
docker/make-certs.sh: a router (mTLS, access control), two daemons and several clients, all in client mode; and what
the router's access control keeps a client from doing (and what it could do without it)."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import threading
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from client.commands.cli import build_parser
from client.daemon.session import PlannerSession, PlannerUnavailable, discover_planners, peer_identity
from planner.agents import build_agent
from planner.simulator import Simulator, run_episode
from server import protocol as P
from server.config import load_config
from server.daemon import RX_LIMIT_FACTOR
from tests.server.helpers import ROOT, boolean_mdp, free_port, start_daemon, start_router, wait_for_planners

DOCKER = ROOT / "docker"
ROLES = ("router", "planner", "evaluator")


def make_certs(directory: Path) -> Path:
    """Run docker/make-certs.sh into ``directory``/certs (skips the test without the openssl command line)."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make certificates")
    subprocess.run(["sh", str(DOCKER / "make-certs.sh"), str(directory / "certs")], check=True, capture_output=True,
                   timeout=120)
    return directory / "certs"


@pytest.fixture()
def site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A deployment directory: certs/ made by make-certs.sh, the current directory of every process (the configs'
    certificate paths are relative, as in the containers' working directories)."""
    make_certs(tmp_path)
    monkeypatch.chdir(tmp_path)
    yield tmp_path


def serve_args(router_endpoint: str, mdp_path: Path) -> list[str]:
    """The image's command plus the overrides of these tests: the router on loopback, a synthetic MDP, a random
    agent (so that the tests check the plumbing, not a planner under development)."""
    return ["--config", str(DOCKER / "planner.json5"), "--connect", router_endpoint, "--mdp", str(mdp_path),
            "--agent", "random"]


def tls_endpoints() -> tuple[str, str]:
    """(what the router listens on, what the others connect to: a name in the router's certificate)."""
    port = free_port()
    return f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"


EVALUATOR = str(DOCKER / "evaluator.json5")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def dockerfile_instructions() -> list[tuple[str, str]]:
    lines = [line for line in (DOCKER / "Dockerfile").read_text().splitlines() if line and not line.startswith("#")]
    return [(line.split(None, 1)[0], line.split(None, 1)[1]) for line in lines]


def test_compose_has_a_router_two_planners_and_an_evaluator(compose: dict) -> None:
    services = compose["services"]
    assert set(services) == {"router", "planner", "evaluator"}
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert services["planner"]["deploy"]["replicas"] == 2
    assert services["planner"]["build"]["dockerfile"] == "docker/Dockerfile"
    assert (DOCKER / services["planner"]["build"]["context"] / "docker" / "Dockerfile").is_file()
    assert services["evaluator"]["image"] == services["planner"]["image"]
    assert services["evaluator"]["build"] == services["planner"]["build"]
    wheel = next(d for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
                 if d.startswith("eclipse-zenoh"))
    assert services["router"]["image"] == "eclipse/zenoh:" + wheel.split("==")[1]   # router and wheel agree
    assert "router" in services["planner"]["depends_on"] and "planner" in services["evaluator"]["depends_on"]
    assert "ports" not in services["router"]            # the router is reachable from the compose network only
    for volume in compose["volumes"]:
        assert any(v.startswith(f"{volume}:") for s in services.values() for v in s.get("volumes", []))


def test_every_referenced_file_exists(compose: dict, tmp_path: Path) -> None:
    certs = make_certs(tmp_path)
    for name, service in compose["services"].items():
        for volume in service.get("volumes", []):
            source, target = volume.split(":")[:2]
            if source.startswith("./certs/"):
                assert (certs / source.removeprefix("./certs/")).is_file(), volume     # made by make-certs.sh
                role = Path(source).stem
                assert role in ("ca", name), f"{name} mounts another role's key: {volume}"
                assert target.startswith(service["working_dir"] + "/certs/")            # where the configs look
            elif source.startswith("."):
                assert (DOCKER / source).is_file(), volume
    for instruction, args in dockerfile_instructions():
        if instruction == "COPY":
            *sources, _ = shlex.split(args)
            for source in sources:
                assert (ROOT / source).exists(), source
    assert (ROOT / ".gitignore").read_text().count("/docker/certs/") == 1      # keys are never committed


def test_the_commands_are_valid_ippc_commands(compose: dict) -> None:
    instructions = dict(dockerfile_instructions())
    assert instructions["FROM"] == "python:3.11-slim"
    assert yaml.safe_load(instructions["ENTRYPOINT"]) == ["ippc"]
    cmd = yaml.safe_load(instructions["CMD"])
    assert compose["services"]["planner"]["command"] == cmd
    parser = build_parser()
    for name in ("planner", "evaluator"):
        args = parser.parse_args(compose["services"][name]["command"])
        assert callable(args.func)
    serve = parser.parse_args(cmd)
    container_config = serve.config
    copied = {shlex.split(a)[1]: shlex.split(a)[0] for i, a in dockerfile_instructions() if i == "COPY"}
    assert (ROOT / copied[container_config]).is_file()
    evaluator = parser.parse_args(compose["services"]["evaluator"]["command"])
    assert evaluator.endpoint == "tls/router:7447"
    mounted = dict(v.split(":")[1::-1] for v in compose["services"]["evaluator"]["volumes"] if v.startswith("./"))
    assert (DOCKER / mounted[evaluator.zenoh_config]).resolve() == Path(EVALUATOR)


def test_the_configs_parse_with_zenoh() -> None:
    import zenoh

    cfg, settings = load_config(DOCKER / "planner.json5")
    assert settings.agent == "vbp" and settings.options == {"lookahead": 9} and settings.workers == 2
    assert settings.identity_from_key                   # a client is the key the router lets it query
    assert peer_identity(zenoh.Config.from_file(EVALUATOR)) == "evaluator"
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tls/router:7447"]'
    assert cfg.get_json("listen/endpoints") == "[]"
    router = zenoh.Config.from_file(str(DOCKER / "router.json5"))
    assert router.get_json("mode") == '"router"'
    assert router.get_json("scouting/multicast/enabled") == "false"
    assert router.get_json("listen/endpoints") == '["tls/0.0.0.0:7447"]'       # no plain TCP listener
    assert router.get_json("transport/link/tls/enable_mtls") == "true"
    assert router.get_json("access_control/enabled") == "true"
    assert router.get_json("access_control/default_permission") == '"deny"'
    limit = RX_LIMIT_FACTOR * settings.max_payload_bytes            # the router drops what the daemons would
    assert json.loads(router.get_json("transport/link/rx/max_message_size")) == limit
    [request_filter] = json.loads(router.get_json("low_pass_filter"))
    assert request_filter["flows"] == ["ingress"] and request_filter["messages"] == ["query"]
    assert request_filter["key_exprs"] == ["ippc/planner/**"] and request_filter["size_limit"] == limit
    for path in [DOCKER / "evaluator.json5", *sorted((ROOT / "server" / "examples").glob("*.json5"))]:
        zenoh.Config.from_file(str(path))


def test_the_readme_section_names_existing_commands() -> None:
    text = (DOCKER / "README.md").read_text()
    parser = build_parser()
    commands = re.findall(r"^\s*ippc (serve|play|router|planners) (.*)$", text, flags=re.M)
    assert {sub for sub, _ in commands} == {"serve", "play", "router", "planners"}
    for sub, rest in commands:
        parser.parse_args([sub, *shlex.split(rest.split("#")[0])])


def test_the_compose_topology_on_loopback(site: Path) -> None:
    """The router, two daemons started with the image's command, and four clients, over loopback with the shipped
    configs: mTLS, access control, and quotas counted by the key the router lets the evaluator query."""
    mdp = boolean_mdp(seed=6, n=6, n_actions=4, horizon=6)
    mdp.save(site / "mdp.npz")
    listen, endpoint = tls_endpoints()
    serve = serve_args(endpoint, site / "mdp.npz")
    with start_router(site, listen, str(DOCKER / "router.json5"), cwd=site):
        with start_daemon(site, *serve, "--planner-id", "replica-1", name="replica-1", cwd=site) as first, \
                start_daemon(site, *serve, "--planner-id", "replica-2", name="replica-2", cwd=site) as second:
            replicas = ["replica-1", "replica-2"]
            assert wait_for_planners(endpoint, replicas, timeout=5.0, zenoh_config=EVALUATOR) == replicas
            listing = subprocess.run([sys.executable, "-m", "client", "planners", "--endpoint", endpoint,
                                      "--zenoh-config", EVALUATOR], cwd=site, capture_output=True, text=True,
                                     timeout=60)
            assert listing.returncode == 0, listing.stderr
            rows = [line.split() for line in listing.stdout.splitlines()[1:]]
            assert rows == [["replica-1", "random", "2", "0", "0"], ["replica-2", "random", "2", "0", "0"]]
            sessions: list[PlannerSession] = []
            try:
                for k in range(4):
                    sessions.append(PlannerSession(endpoint=endpoint, instance=mdp.name, agent=None, timeout=60,
                                                   seed=k, zenoh_config=EVALUATOR))
                assert sorted(s.planner_id for s in sessions) == ["replica-1", "replica-1", "replica-2", "replica-2"]
                assert all(s.agent == "random" and s.options == {"seed": 0} for s in sessions)
                actions: dict[int, list[int]] = {}

                def episode(k: int) -> None:
                    s, sim = sessions[k], Simulator(mdp, k)
                    state, chosen = sim.reset(), []
                    s.start_episode(k)
                    for t in range(mdp.horizon):
                        reply = s.act(t, state, mdp.horizon - t)
                        assert "fallback" not in reply.diagnostics
                        chosen.append(reply.action_index)
                        state, _ = sim.step(state, reply.action_index, t)
                    actions[k] = chosen

                threads = [threading.Thread(target=episode, args=(k,)) for k in range(4)]
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join(120)
                assert sorted(actions) == [0, 1, 2, 3]
                opened = first.events("open") + second.events("open")     # counted by the router-checked key
                assert [e["client"] for e in opened] == ["evaluator"] * 4
            finally:
                for s in sessions:
                    s.close()
    for k in range(4):
        reference = run_episode(mdp, build_agent("random", mdp), k)
        assert actions[k] == reference.actions.tolist()


def test_peers_without_a_certificate_of_the_ca_cannot_connect(site: Path) -> None:
    (site / "plain.json5").write_text('{mode: "client"}')
    (site / "tls-only.json5").write_text('{mode: "client", transport: {link: {tls: '
                                         '{root_ca_certificate: "certs/ca.pem"}}}}')
    other = make_certs(site / "other-ca")                 # a certificate "evaluator" from another CA
    (site / "foreign.json5").write_text(
        (DOCKER / "evaluator.json5").read_text().replace('"certs/evaluator', f'"{other}/evaluator'))
    listen, endpoint = tls_endpoints()
    with start_router(site, listen, str(DOCKER / "router.json5"), cwd=site):
        assert discover_planners(endpoint, timeout=5.0, zenoh_config=EVALUATOR) == []      # the router admits it
        for config in ("plain.json5", "tls-only.json5", "foreign.json5"):
            with pytest.raises(PlannerUnavailable, match="cannot connect"):
                discover_planners(endpoint, timeout=2.0, zenoh_config=config)
        with pytest.raises(PlannerUnavailable, match="cannot connect"):
            discover_planners(endpoint.replace("tls/", "tcp/"), timeout=2.0)


def test_a_client_fails_over_to_the_other_replica(site: Path) -> None:
    """Two replicas behind a router; the one serving the client dies; the client goes on with the other."""
    from client.daemon.play import play

    mdp = boolean_mdp(seed=7, n=5, n_actions=3, horizon=8)
    mdp.save(site / "mdp.npz")
    listen, router_endpoint = tls_endpoints()
    serve = serve_args(router_endpoint, site / "mdp.npz")
    with start_router(site, listen, str(DOCKER / "router.json5"), cwd=site):
        replicas = {name: start_daemon(site, *serve, "--planner-id", name, name=name, cwd=site)
                    for name in ("replica-1", "replica-2")}
        try:
            def kill_my_replica(e: int, played: object) -> None:
                if e == 0:
                    victim = replicas[played.planners[-1]]  # type: ignore[attr-defined]
                    victim.proc.kill()
                    victim.wait(10)

            report = play(mdp, episodes=3, seed=2, endpoint=router_endpoint, timeout=20, reconnect_seconds=20,
                          on_episode=kill_my_replica, zenoh_config=EVALUATOR)
        finally:
            for proc in replicas.values():
                proc.stop()
    first, second = report.episodes[0].planners[0], report.episodes[1].planners[-1]
    assert {first, second} == {"replica-1", "replica-2"}
    assert report.episodes[1].reconnects == 1 and report.episodes[2].planners == (second,)
    for k, played in enumerate(report.episodes):
        assert played.episode.actions.tolist() == run_episode(mdp, build_agent("random", mdp), 2 + k).actions.tolist()


def test_daemons_come_back_after_a_router_restart(site: Path) -> None:
    import time

    mdp = boolean_mdp(seed=8, n=4, n_actions=3, horizon=4)
    mdp.save(site / "mdp.npz")
    listen, router_endpoint = tls_endpoints()
    router = start_router(site, listen, str(DOCKER / "router.json5"), cwd=site)
    try:
        with start_daemon(site, *serve_args(router_endpoint, site / "mdp.npz"), "--agent", "noop",
                          "--planner-id", "survivor", cwd=site):
            assert wait_for_planners(router_endpoint, ["survivor"], timeout=5.0,
                                     zenoh_config=EVALUATOR) == ["survivor"]
            router.stop()
            router = start_router(site, listen, str(DOCKER / "router.json5"), cwd=site)
            deadline = time.monotonic() + 30
            while not discover_planners(router_endpoint, timeout=2.0, zenoh_config=EVALUATOR):
                assert time.monotonic() < deadline, "the daemon did not reconnect to the restarted router"
                time.sleep(0.2)
            with PlannerSession(endpoint=router_endpoint, instance=mdp.name, agent=None, timeout=10,
                                zenoh_config=EVALUATOR) as s:
                assert s.planner_id == "survivor" and s.act(0, mdp.init_state, 4).action_index == 0
    finally:
        router.stop()


@pytest.mark.parametrize("access_control", [True, False], ids=["shipped", "without-access-control"])
def test_access_control_keeps_a_client_from_serving_or_posing_as_a_planner(site: Path, access_control: bool) -> None:
    """Mallory holds a client certificate (she may use the planners). With the shipped router she can neither read
    alice's requests by declaring the planner's queryable, nor pose as a planner with a liveliness token and a
    status of 0 sessions (which would draw every new session to her), nor send under another key than the one her
    quotas are counted by (rpc/evaluator). Without access control she can do all three."""
    import zenoh

    from client.daemon.session import client_config

    mdp = boolean_mdp(seed=2, n=4, n_actions=3, horizon=4)
    mdp.save(site / "mdp.npz")
    router_config = DOCKER / "router.json5"
    if not access_control:
        router_config = site / "open-router.json5"
        router_config.write_text((DOCKER / "router.json5").read_text().replace("enabled: true", "enabled: false"))
    listen, endpoint = tls_endpoints()
    overheard: list[str] = []

    def eavesdrop(query: zenoh.Query) -> None:        # reads, and stays silent (it could as well answer)
        overheard.append(query.payload.to_string() if query.payload is not None else "")

    def pose(query: zenoh.Query) -> None:             # a planner with no sessions: where new sessions go
        query.reply(query.key_expr, b'{"schema": 2, "type": "status", "planner": "evil", "agent": "vbp", '
                                    b'"workers": 1, "sessions": 0, "compiles": 0}')

    with start_router(site, listen, str(router_config), cwd=site), \
            start_daemon(site, *serve_args(endpoint, site / "mdp.npz"), "--planner-id", "real", cwd=site), \
            zenoh.open(client_config(endpoint, 10.0, EVALUATOR)) as mallory:
        assert wait_for_planners(endpoint, ["real"], timeout=5.0, zenoh_config=EVALUATOR) == ["real"]
        spy = mallory.declare_queryable("ippc/planner/real/rpc/**", eavesdrop)
        fake = mallory.declare_queryable("ippc/planner/evil/rpc", pose)
        token = mallory.liveliness().declare_token("ippc/planner/evil/alive")
        # a round trip on mallory's link: the router has processed her declarations before it answers this
        list(mallory.get("ippc/planner/nobody/rpc/evaluator", timeout=5.0))     # (no queryable of hers matches)
        listed = discover_planners(endpoint, timeout=5.0, zenoh_config=EVALUATOR)
        with PlannerSession(endpoint=endpoint, instance=mdp.name, agent=None, planner_id="real", timeout=10,
                            zenoh_config=EVALUATOR) as alice:
            alice.start_episode(0)
            alice.act(0, mdp.init_state, mdp.horizon)
        for entity in (spy, fake, token):
            entity.undeclare()
        # her quotas are the evaluator's: she cannot send under another key (the router drops it)
        status = b'{"schema": 2, "type": "status"}'
        chosen = [[r.ok is not None for r in mallory.get(key, payload=status, timeout=2.0)]
                  for key in ("ippc/planner/real/rpc", "ippc/planner/real/rpc/someone-else")]
    if access_control:
        assert not any(ok for oks in chosen for ok in oks)
        assert listed == ["real"] and overheard == []
    else:
        assert chosen == [[True], [True]]           # the daemon answers (the plain key with an error)
        assert listed == ["evil", "real"]
        assert any(alice.session_id in text and '"token"' in text for text in overheard)   # she has alice's token


def test_the_router_drops_oversized_requests_before_any_daemon(site: Path) -> None:
    """The shipped router drops requests over 4 MiB on the way in (low_pass_filter): a daemon that would take 8 MiB
    (max_payload_bytes 16 MiB here, so that only the router can be what drops them) never sees them, and serves on."""
    import zenoh

    from client.daemon.session import client_config

    mdp = boolean_mdp(seed=3, n=4, n_actions=3, horizon=4)
    mdp.save(site / "mdp.npz")
    text = (DOCKER / "planner.json5").read_text()
    assert "shutdown_grace: 10," in text
    (site / "planner.json5").write_text(text.replace("shutdown_grace: 10,", "shutdown_grace: 10, "
                                                                             "max_payload_bytes: 16777216,"))
    listen, endpoint = tls_endpoints()
    serve = serve_args(endpoint, site / "mdp.npz")
    serve[1] = str(site / "planner.json5")
    with start_router(site, listen, str(DOCKER / "router.json5"), cwd=site), \
            start_daemon(site, *serve, "--planner-id", "big", cwd=site) as daemon, \
            zenoh.open(client_config(endpoint, 10.0, EVALUATOR)) as evaluator:
        assert wait_for_planners(endpoint, ["big"], timeout=5.0, zenoh_config=EVALUATOR) == ["big"]
        huge = b"{" + b" " * (8 * 2**20) + b"}"
        for _ in range(2):        # the first of the link is dropped by the receive limit, the next by the filter
            assert all(r.ok is None for r in evaluator.get("ippc/planner/big/rpc/evaluator", payload=huge,
                                                           timeout=5.0))
        replies = list(evaluator.get("ippc/planner/big/rpc/evaluator", payload=b"{" + b" " * 2**21 + b"}",
                                     timeout=10.0))           # 2 MiB: through the router, decoded by the daemon
        assert len(replies) == 1 and replies[0].ok is not None
        assert isinstance(P.decode_reply(replies[0].ok.payload.to_bytes()), P.ErrorReply)
        assert not any("exceeds the limit" in e.get("message", "") for e in daemon.log_events())
