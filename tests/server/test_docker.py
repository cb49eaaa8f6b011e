"""docker/ without a Docker engine: the compose structure, the files and commands it references, the configs (parsed
by zenoh), and the same topology run on loopback: a router, two daemons and several clients, all in client mode."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import pytest
import yaml

from client.commands.cli import build_parser
from client.daemon.session import PlannerSession, discover_planners
from planner.agents import build_agent
from planner.simulator import Simulator, run_episode
from server.config import load_config
from tests.server.helpers import ROOT, boolean_mdp, free_port, start_daemon, start_router, wait_for_planners

DOCKER = ROOT / "docker"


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
    for volume in compose["volumes"]:
        assert any(v.startswith(f"{volume}:") for s in services.values() for v in s.get("volumes", []))


def test_every_referenced_file_exists(compose: dict) -> None:
    for service in compose["services"].values():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (DOCKER / source).is_file(), volume
    for instruction, args in dockerfile_instructions():
        if instruction == "COPY":
            *sources, _ = shlex.split(args)
            for source in sources:
                assert (ROOT / source).exists(), source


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
    assert evaluator.endpoint == "tcp/router:7447"


def test_the_configs_parse_with_zenoh() -> None:
    import zenoh

    cfg, settings = load_config(DOCKER / "planner.json5")
    assert settings.agent == "vbp" and settings.options == {"lookahead": 9} and settings.workers == 2
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tcp/router:7447"]'
    assert cfg.get_json("listen/endpoints") == "[]"
    router = zenoh.Config.from_file(str(DOCKER / "router.json5"))
    assert router.get_json("mode") == '"router"'
    assert router.get_json("scouting/multicast/enabled") == "false"
    for example in sorted((ROOT / "server" / "examples").glob("*.json5")):
        zenoh.Config.from_file(str(example))


def test_the_readme_section_names_existing_commands() -> None:
    text = (DOCKER / "README.md").read_text()
    parser = build_parser()
    commands = re.findall(r"^\s*ippc (serve|play|router|planners) (.*)$", text, flags=re.M)
    assert {sub for sub, _ in commands} == {"serve", "play", "router", "planners"}
    for sub, rest in commands:
        parser.parse_args([sub, *shlex.split(rest.split("#")[0])])


def test_the_compose_topology_on_loopback(tmp_path: Path) -> None:
    """The router, two daemons started with the image's command, and four clients, over loopback.

    The daemons get the image's command plus three overrides: the router's loopback endpoint, a synthetic MDP
    and ``--agent random`` (so that this test checks the plumbing, not a planner under development).
    """
    mdp = boolean_mdp(seed=6, n=6, n_actions=4, horizon=6)
    mdp.save(tmp_path / "mdp.npz")
    port = free_port()
    router_endpoint = f"tcp/127.0.0.1:{port}"
    serve = ["--config", str(DOCKER / "planner.json5"), "--connect", router_endpoint,
             "--mdp", str(tmp_path / "mdp.npz"), "--agent", "random"]
    with start_router(tmp_path, router_endpoint, str(DOCKER / "router.json5")):
        with start_daemon(tmp_path, *serve, "--planner-id", "replica-1", name="replica-1"), \
                start_daemon(tmp_path, *serve, "--planner-id", "replica-2", name="replica-2"):
            replicas = ["replica-1", "replica-2"]
            assert wait_for_planners(router_endpoint, replicas, timeout=5.0) == replicas
            listing = subprocess.run([sys.executable, "-m", "client", "planners", "--endpoint", router_endpoint],
                                     cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert listing.returncode == 0, listing.stderr
            rows = [line.split() for line in listing.stdout.splitlines()[1:]]
            assert rows == [["replica-1", "random", "2", "0", "0"], ["replica-2", "random", "2", "0", "0"]]
            sessions: list[PlannerSession] = []
            try:
                for k in range(4):
                    sessions.append(PlannerSession(endpoint=router_endpoint, instance=mdp.name, agent=None,
                                                   timeout=60, seed=k))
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
            finally:
                for s in sessions:
                    s.close()
    for k in range(4):
        reference = run_episode(mdp, build_agent("random", mdp), k)
        assert actions[k] == reference.actions.tolist()


def test_a_client_fails_over_to_the_other_replica(tmp_path: Path) -> None:
    """Two replicas behind a router; the one serving the client dies; the client goes on with the other."""
    from client.daemon.play import play

    mdp = boolean_mdp(seed=7, n=5, n_actions=3, horizon=8)
    mdp.save(tmp_path / "mdp.npz")
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    serve = ["--config", str(DOCKER / "planner.json5"), "--connect", router_endpoint,
             "--mdp", str(tmp_path / "mdp.npz"), "--agent", "random"]
    with start_router(tmp_path, router_endpoint, str(DOCKER / "router.json5")):
        replicas = {name: start_daemon(tmp_path, *serve, "--planner-id", name, name=name)
                    for name in ("replica-1", "replica-2")}
        try:
            def kill_my_replica(e: int, played: object) -> None:
                if e == 0:
                    victim = replicas[played.planners[-1]]  # type: ignore[attr-defined]
                    victim.proc.kill()
                    victim.wait(10)

            report = play(mdp, episodes=3, seed=2, endpoint=router_endpoint, timeout=20, reconnect_seconds=20,
                          on_episode=kill_my_replica)
        finally:
            for proc in replicas.values():
                proc.stop()
    first, second = report.episodes[0].planners[0], report.episodes[1].planners[-1]
    assert {first, second} == {"replica-1", "replica-2"}
    assert report.episodes[1].reconnects == 1 and report.episodes[2].planners == (second,)
    for k, played in enumerate(report.episodes):
        assert played.episode.actions.tolist() == run_episode(mdp, build_agent("random", mdp), 2 + k).actions.tolist()


def test_daemons_come_back_after_a_router_restart(tmp_path: Path) -> None:
    import time

    mdp = boolean_mdp(seed=8, n=4, n_actions=3, horizon=4)
    mdp.save(tmp_path / "mdp.npz")
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(tmp_path, router_endpoint, str(DOCKER / "router.json5"))
    try:
        with start_daemon(tmp_path, "--config", str(DOCKER / "planner.json5"), "--connect", router_endpoint,
                          "--mdp", str(tmp_path / "mdp.npz"), "--agent", "noop", "--planner-id", "survivor"):
            assert wait_for_planners(router_endpoint, ["survivor"], timeout=5.0) == ["survivor"]
            router.stop()
            router = start_router(tmp_path, router_endpoint, str(DOCKER / "router.json5"))
            deadline = time.monotonic() + 30
            while not discover_planners(router_endpoint, timeout=2.0):
                assert time.monotonic() < deadline, "the daemon did not reconnect to the restarted router"
                time.sleep(0.2)
            with PlannerSession(endpoint=router_endpoint, instance=mdp.name, agent=None, timeout=10) as s:
                assert s.planner_id == "survivor" and s.act(0, mdp.init_state, 4).action_index == 0
    finally:
        router.stop()
