"""``ippc agents``: every option and preset of an agent is listed."""

from __future__ import annotations

import pytest

from client.commands.cli import main
from planner.agents import agent_class


def test_agents_lists_options_and_presets(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents", "vbp"]) == 0
    out = capsys.readouterr().out
    for opt in agent_class("vbp").options:
        assert f"    {opt.name} ({opt.type.__name__}, default {opt.default!r}" in out
    assert "preset=paper: schedule=sweep, iterations=500" in out


def test_agents_lists_the_named_presets(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents"]) == 0
    assert "preset competition (--preset competition): agent thts, preset=competition" in capsys.readouterr().out
    assert main(["agents", "competition"]) == 0
    assert capsys.readouterr().out.startswith("preset competition (--preset competition): agent thts")
    assert main(["plan", "sysadmin_inst_mdp__1", "--preset", "competition", "--option", "trials=5",
                 "--option", "seconds=0"]) == 0
    out = capsys.readouterr().out
    assert "agent      thts {" in out and "'preset': 'competition'" in out and "iterations 5 " in out
    assert main(["plan", "sysadmin_inst_mdp__1", "--preset", "nope"]) == 2
    assert "--preset 'nope': presets are competition" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["serve"], ["play", "sysadmin_inst_mdp__1"], ["simulate", "sysadmin_inst_mdp__1"],
                                     ["plan", "sysadmin_inst_mdp__1"],
                                     ["compete", "--server", "localhost:2323", "--instance", "x"]])
def test_every_command_resolves_a_preset_through_the_one_registry(command: list[str]) -> None:
    from client.commands.arguments import selected_agent
    from client.commands.cli import build_parser

    args = build_parser().parse_args([*command, "--preset", "competition", "--option", "trials=5"])
    assert selected_agent(args) == ("thts", {"preset": "competition", "trials": "5"})
    plain = build_parser().parse_args([*command, "--agent", "vbp"])
    assert selected_agent(plain) == ("vbp", {})
