"""Every command that takes an instance takes it the way ``ippc compile`` does: a shipped name, a compiled ``.npz``,
or ``DOMAIN.rddl INSTANCE.rddl`` (``--instances domain.rddl,instance.rddl`` for ``ippc evaluate``), through one
resolver (``client.results.instances.resolve_instance``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from client.commands.cli import main
from client.results.instances import InstanceRef, load_mdp, parse_instance_spec, resolve_instance
from client.results.store import Store
from planner.agents import build_agent
from planner.rddl import compile_text
from planner.simulator import run_episode
from tests.rddl.toy import DOMAIN, INSTANCE


@pytest.fixture()
def toy_files(tmp_path: Path) -> tuple[str, str]:
    domain, instance = tmp_path / "toy_domain.rddl", tmp_path / "toy_instance.rddl"
    domain.write_text(DOMAIN)
    instance.write_text(INSTANCE)
    return str(domain), str(instance)


def test_the_resolver_takes_names_npz_files_and_rddl_pairs(toy_files: tuple[str, str], tmp_path: Path) -> None:
    pair = resolve_instance(list(toy_files))
    assert pair.rddl_files == tuple(str(Path(f).resolve()) for f in toy_files) and not pair.is_named
    mdp = load_mdp(pair)
    assert mdp.state_names == compile_text(DOMAIN, INSTANCE).state_names == ("on(b1)", "on(b2)")
    mdp.save(tmp_path / "toy.npz")
    assert load_mdp(resolve_instance([str(tmp_path / "toy.npz")])).state_names == mdp.state_names
    named = resolve_instance(["sysadmin_inst_mdp__1"])
    assert named.is_named and named.rddl_files is None
    # the evaluation spec resolves the same pair to the same reference
    assert parse_instance_spec(",".join(toy_files)) == [pair]


@pytest.mark.parametrize("tokens, message", [
    (["only_domain.rddl"], "give the domain file and the instance file"),
    (["missing.npz"], "no such file 'missing.npz'"),
    (["a.rddl", "b.rddl"], "no such RDDL file 'a.rddl'"),
    (["a", "b", "c"], "got 3 arguments"),
])
def test_the_resolver_refuses_clearly(tokens: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        resolve_instance(tokens)


def test_bad_rddl_pairs_in_an_instance_spec(toy_files: tuple[str, str]) -> None:
    with pytest.raises(ValueError, match="a domain file without its instance file"):
        parse_instance_spec(f"{toy_files[0]}")
    with pytest.raises(ValueError, match="a domain file without its instance file"):
        parse_instance_spec(f"{toy_files[0]},sysadmin:1")


def test_plan_and_simulate_take_rddl_files(toy_files: tuple[str, str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", *toy_files, "--agent", "vbp", "--lookahead", "2"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^instance   toy_1 \(steps left 10\)", out, re.MULTILINE), out
    assert main(["simulate", *toy_files, "--agent", "random", "--episodes", "3", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    mdp = compile_text(DOMAIN, INSTANCE)
    expected = [run_episode(mdp, build_agent("random", mdp), 5 + e).total for e in range(3)]
    mean = sum(expected) / 3
    assert re.search(rf"^toy_1 random: {mean:.3f} ± ", out, re.MULTILINE), out


@pytest.mark.parametrize("where", [["--local"], []], ids=["local", "daemon"])
def test_evaluate_stores_an_rddl_pair_and_replays_it(toy_files: tuple[str, str], tmp_path: Path, where: list[str],
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """In-process or through a daemon that compiles the RDDL texts it is sent: the same episodes, replayable."""
    db = tmp_path / "store.sqlite"
    argv = ["evaluate", *where, "--agents", "random,noop", "--instances", ",".join(toy_files), "--episodes", "2",
            "--db", str(db), "--no-progress"]
    assert main(argv) == 0
    with Store(db, create=False, readonly=True) as store:
        record = store.instance("toy_1")
        assert record is not None and InstanceRef(record.source).rddl_files is not None
        assert record.domain == "toy_mdp"
        totals = sorted(e.total for e in store.episodes(run_id=1))
    mdp = compile_text(DOMAIN, INSTANCE)
    assert len(totals) == 2 and all(-1e-9 <= t <= mdp.horizon * mdp.n_states for t in totals)
    assert main(["replay", "--db", str(db), "--run", "1", "--verify"]) == 0
    assert "2 episodes replay identically" in capsys.readouterr().out


def test_play_sends_rddl_files_to_the_daemon(toy_files: tuple[str, str], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """The daemon compiles the RDDL texts itself (it has no such shipped instance) and plays the same episodes."""
    from client.daemon.local import LocalDaemon

    daemon = LocalDaemon(["--agent", "random", "--planner-id", "local"], log_path=tmp_path / "local.log")
    try:
        assert main(["play", *toy_files, "--episodes", "2", "--seed", "1", "--endpoint", daemon.endpoint,
                     "--timeout", "20"]) == 0
    finally:
        assert daemon.stop() == 0
    mdp = compile_text(DOMAIN, INSTANCE)
    returns = [run_episode(mdp, build_agent("random", mdp), 1 + e).total for e in range(2)]
    out = capsys.readouterr().out
    assert re.search(rf"mean return {sum(returns) / 2:.4f} ", out), out
