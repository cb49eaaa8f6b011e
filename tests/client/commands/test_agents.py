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
