"""Named presets: one complete configuration (an agent and its options) resolvable by build_agent."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents import PRESETS, AgentError, agent_class, build_agent, preset_names, resolve_agent
from planner.agents.base import canonical_options
from planner.agents.thts import THTSAgent
from tests.agents.mdps import random_factored_mdp


def test_competition_preset_is_thts_with_its_options() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), horizon=4)
    agent = build_agent("competition", mdp)
    assert isinstance(agent, THTSAgent)
    expected = {**{opt.name: opt.default for opt in THTSAgent.options}, **THTSAgent.presets["competition"]}
    assert {k: v for k, v in agent.config.items() if k != "preset"} == expected
    assert "competition" in preset_names() and PRESETS["competition"].agent == "thts"


def test_explicit_options_override_a_preset_and_runs_are_named_by_it() -> None:
    agent, options = resolve_agent("competition", {"seconds": 0.25})
    assert agent == "thts" and options == {"preset": "competition", "seconds": 0.25}
    mdp = random_factored_mdp(np.random.default_rng(1), horizon=4)
    assert build_agent("competition", mdp, seconds=0.25).config["seconds"] == 0.25
    assert canonical_options(agent_class(agent), {"preset": "competition"}) == {"preset": "competition"}
    assert resolve_agent("vbp") == ("vbp", {})


def test_unknown_names_list_agents_and_presets() -> None:
    with pytest.raises(AgentError, match="unknown agent 'competitoin'; agents are .*thts.*; presets are competition"):
        resolve_agent("competitoin")
