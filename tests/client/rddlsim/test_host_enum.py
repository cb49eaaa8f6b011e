"""Enum-valued tasks through ``ippc host`` and the planner daemon (issue 13), on IPPC 2018 earth_observation 1
(rddlrepository): ``visibility(?p)`` takes ``@high``/``@medium``/``@low`` and ``slew(?d)`` takes an enum argument.

Turns carry enum values as rddlsim writes them, actions name enum arguments as rddlsim names them, an unknown enum
value in an action ends the session clearly; ``ippc compete`` (local player, and daemon player on a real daemon)
against ``ippc host`` plays exactly the episodes ``ippc evaluate`` plays with the same agent and seeds."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from client.commands.cli import main
from client.results.evaluate import evaluate, plan_jobs
from client.results.instances import parse_instance_spec
from client.results.replay import first_difference, mdp_for
from client.results.runners import InProcessRunner
from client.results.runs import run_specs
from client.results.store import Store
from planner.agents import REGISTRY
from planner.rddl import repository
from tests.client.rddlsim.hosting import RawClient, action, actions, hosted, next_event, running_host, session_request
from tests.server.fake_agents import AGENTS
from tests.server.helpers import free_port, start_daemon, write_config

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")
INSTANCE = "ippc2018/earth_observation:1"
ROUNDS = 2
AGENT = "statehash"     # its action is a function of every state value: a wrong enum index changes it


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A planner daemon (with the test agents) listening on a free loopback port."""
    tmp = tmp_path_factory.mktemp("daemon")
    config = write_config(tmp / "d.json5", {"plugins": {"ippc": {"agents": AGENTS}}})
    where = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp, "--config", str(config), "--agent", "random", "--listen", where, "--workers", "1"):
        yield where


@pytest.fixture()
def statehash(monkeypatch: pytest.MonkeyPatch) -> None:
    """The test agent, also for the local player and ippc evaluate in this process."""
    monkeypatch.setitem(REGISTRY, AGENT, AGENTS[AGENT])


def compete(address: tuple[str, int], client: str, capsys: pytest.CaptureFixture[str], *extra: str) -> list[float]:
    """Run ``ippc compete`` with ``AGENT`` against the host and read back the round rewards it printed."""
    host, port = address
    status = main(["compete", "--server", f"{host}:{port}", "--instance", INSTANCE, "--agent", AGENT,
                   "--client-name", client, "--evaluate-seeds", "--seed", "0", "--reply-timeout", "60",
                   "--connect-timeout", "60", *extra])
    out, err = capsys.readouterr()
    assert status == 0, out + err
    assert "warning" not in err and "add up" not in out, out + err
    horizon = hosted(INSTANCE).mdp.horizon
    return [float(x) for x in re.findall(rf"^round \d+: reward (\S+) in {horizon} turns", out, re.M)]


def test_turns_name_enum_values_and_an_unknown_enum_argument_ends_the_session(tmp_path: Path) -> None:
    instance = hosted(INSTANCE)
    mdp = instance.mdp
    visibility = mdp.state_names.index("visibility(p0101)")
    with running_host(tmp_path / "h.sqlite", [INSTANCE], rounds=1) as server:
        raw = RawClient(server.address)
        raw.send(session_request(INSTANCE, "enum-probe"))
        assert raw.receive_xml().tag == "session-init"
        raw.send("<round-request/>")
        assert raw.receive_xml().tag == "round-init"
        turn = raw.receive_xml()
        values = {(f.findtext("fluent-name"), tuple(a.text for a in f.findall("fluent-arg"))):
                  f.findtext("fluent-value") for f in turn.iter("observed-fluent")}
        assert values["visibility", ("p0101",)] == mdp.value_names[visibility][mdp.init_state[visibility]]
        assert values["visibility", ("p0101",)] in ("@high", "@medium", "@low")
        raw.send(actions(action("slew", "@up")))
        assert raw.closed_by_server()
        detail = next_event(server, "session-error").detail
        assert "slew(@up): @up is not a value of argument 1 of slew (its values: @east, @north-east, @south-east)" \
            in detail
        raw.close()


@pytest.mark.usefixtures("statehash")
def test_compete_against_host_plays_an_enum_task_as_evaluate_does(tmp_path: Path, endpoint: str,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "enum.sqlite"
    with running_host(db, [INSTANCE], rounds=ROUNDS) as server:
        printed = {"local": compete(server.address, "local", capsys, "--local")}
        next_event(server, "session-end")
        printed["daemon"] = compete(server.address, "daemon", capsys, "--endpoint", endpoint)
        next_event(server, "session-end")
    with Store(db) as store:
        hosted_runs = {r.key.agent: r for r in store.runs()}
        specs = run_specs([AGENT], [])
        jobs, summary = plan_jobs(store, specs, parse_instance_spec(INSTANCE), ROUNDS, 0, "local")
        evaluate(store, InProcessRunner("test"), jobs, summary, progress=False)
        evaluated = store.episodes(run_id=summary.run_ids[0])
        mdp = mdp_for(store, INSTANCE)
        enum_columns = [i for i, names in enumerate(mdp.value_names) if len(names) > 2]
        for client in ("local", "daemon"):
            episodes = store.episodes(run_id=hosted_runs[f"host:{client}"].id)
            assert [e.status for e in episodes] == ["ok"] * ROUNDS
            assert printed[client] == [e.total for e in episodes]
            for ours, theirs in zip(episodes, evaluated, strict=True):
                assert (ours.seed, ours.total) == (theirs.seed, theirs.total), client
                steps, reference = store.steps(ours.id), store.steps(theirs.id)
                assert [s.action for s in steps] == [s.action for s in reference], client
                assert first_difference(mdp, ours, steps) is None                  # replay --verify
            states = np.array([s.state for e in episodes for s in store.steps(e.id)])
            assert np.any(states[:, enum_columns] == 2)   # an enum variable took its third value on the wire
        assert len({s.action for e in evaluated for s in store.steps(e.id)}) > 1  # the agent really chose
