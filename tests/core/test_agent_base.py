"""Agent registry and declared options."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.base import Option, canonical_options, resolve_options
from planner.agents.baselines import RandomAgent
from planner.simulator import run_episode
from tests.agents.mdps import random_factored_mdp


def test_unknown_agent_lists_the_agents() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    with pytest.raises(AgentError, match="unknown agent 'vpb'; agents are .*noop.*random"):
        build_agent("vpb", mdp)


def test_unknown_option_lists_the_options() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    with pytest.raises(AgentError, match="unknown option.*depth.*options are seed"):
        build_agent("random", mdp, depth=3)


@pytest.mark.parametrize(("option", "value", "message"), [
    (Option("k", int, 1, "", minimum=1), "0", "below the minimum"),
    (Option("k", int, 1, ""), "1.5", "not a valid int"),
    (Option("k", float, 1.0, ""), "nan", "not a valid float"),
    (Option("k", bool, True, ""), "maybe", "not a valid bool"),
    (Option("k", str, "a", "", choices=("a", "b")), "c", "not one of a, b"),
])
def test_option_parse_errors(option: Option, value: str, message: str) -> None:
    with pytest.raises(AgentError, match=message):
        option.parse(value)


def test_option_parse_accepts_command_line_strings() -> None:
    assert Option("k", int, 1, "").parse("7") == 7
    assert Option("k", float, 1.0, "").parse("0.25") == 0.25
    assert Option("k", bool, False, "").parse("true") is True


def test_random_agent_is_reproducible_per_episode_seed() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), horizon=15)
    agent = build_agent("random", mdp, seed=3)
    first = run_episode(mdp, agent, seed=1).actions
    run_episode(mdp, agent, seed=2)
    assert np.array_equal(run_episode(mdp, agent, seed=1).actions, first)


def test_act_rejects_bad_states_and_steps() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    agent = build_agent("noop", mdp)
    with pytest.raises(ValueError, match="shape"):
        agent.act([0, 0], 3)
    with pytest.raises(ValueError, match="outside 0..1"):
        agent.act([5, 0, 0], 3)
    with pytest.raises(AgentError, match="steps_left"):
        agent.act(mdp.init_state, 0)


# ------------------------------------------------------------------------------------------------ presets
class _PresetAgent(RandomAgent):
    name = "preset_test"
    options = (*RandomAgent.options, Option("depth", int, 3, "", minimum=1), Option("width", int, 2, ""))
    presets = {"deep": {"depth": 9, "width": 5}}


def test_a_preset_sets_its_options_and_explicit_ones_override_it() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    agent = _PresetAgent(mdp, preset="deep", width="7")
    assert agent.config == {"seed": 0, "depth": 9, "width": 7, "preset": "deep"}
    assert _PresetAgent(mdp).config == {"seed": 0, "depth": 3, "width": 2}
    with pytest.raises(AgentError, match="unknown preset 'shallow'; presets are deep"):
        _PresetAgent(mdp, preset="shallow")
    with pytest.raises(AgentError, match="option depth: 0 is below the minimum"):
        _PresetAgent(mdp, preset="deep", depth=0)


def test_canonical_options_keep_the_preset_and_what_differs_from_it() -> None:
    assert canonical_options(_PresetAgent, {"preset": "deep", "depth": "9", "width": 4}) == {
        "preset": "deep", "width": 4}
    assert canonical_options(_PresetAgent, {"depth": 3, "seed": "1"}) == {"seed": 1}
    assert resolve_options(_PresetAgent, {"preset": "deep"})["depth"] == 9
