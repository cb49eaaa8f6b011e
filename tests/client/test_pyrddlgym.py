"""``client.pyrddlgym.PlannerAgent`` inside pyRDDLGym's own environment: states and actions cross with pyRDDLGym's
names, the agent counts the steps left itself, and pyRDDLGym's rewards are our R(s, a) along its trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyRDDLGym
import pytest
from pyRDDLGym.core.compiler.model import RDDLPlanningModel
from pyRDDLGym.core.policy import BaseAgent

from client.pyrddlgym import PlannerAgent
from planner.errors import UsageError
from planner.rddl import catalog
from planner.rddl.naming import from_pyrddlgym_name, pyrddlgym_name
from tests.rddl.toy import DOMAIN, INSTANCE


def test_names_map_to_pyrddlgym_and_back() -> None:
    for ours, objects in [("running(c1)", ["c1"]), ("at(x1,y2)", ["x1", "y2"]), ("move-north", [])]:
        theirs = RDDLPlanningModel.ground_var(ours.split("(")[0], objects)
        assert pyrddlgym_name(ours) == theirs and from_pyrddlgym_name(theirs) == ours


@pytest.fixture()
def toy_files(tmp_path: Path) -> tuple[Path, Path]:
    domain, instance = tmp_path / "domain.rddl", tmp_path / "instance.rddl"
    domain.write_text(DOMAIN)
    instance.write_text(INSTANCE)
    return domain, instance


def test_a_users_own_loop_counts_steps_and_sees_our_rewards(toy_files: tuple[Path, Path],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    env = pyRDDLGym.make(str(toy_files[0]), str(toy_files[1]))
    agent = PlannerAgent(*toy_files, agent="exact")
    assert isinstance(agent, BaseAgent)
    asked: list[int] = []
    act = agent.agent.act
    monkeypatch.setattr(agent.agent, "act", lambda state, steps_left: asked.append(steps_left) or act(state,
                                                                                                      steps_left))
    mdp = agent.mdp
    for episode in range(2):  # the second episode starts without a reset: the agent starts one itself
        state, _ = env.reset(seed=episode)
        rewards, ours = [], []
        for _ in range(env.horizon):
            action = agent.sample_action(state)
            assert set(action) <= {pyrddlgym_name(f) for f in mdp.action_fluents} and all(action.values())
            row = np.array([pyrddlgym_name(f) in action for f in mdp.action_fluents])
            index = int(np.flatnonzero((mdp.actions == row).all(axis=1))[0])
            ours.append(mdp.reward(agent.state_vector(state), index))
            state, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
            assert not terminated
        assert rewards == pytest.approx(ours)
    assert asked == list(range(mdp.horizon, 0, -1)) * 2 and agent.episodes == 2


def test_one_episode_of_vbp_in_evaluate() -> None:
    files = catalog.find("sysadmin_inst_mdp__1")
    env = pyRDDLGym.make(str(files.domain_path), str(files.instance_path))
    agent = PlannerAgent(files.domain_path, files.instance_path, agent="vbp", lookahead=2, preset="fast")
    stats = agent.evaluate(env, episodes=1, seed=3)
    noop = PlannerAgent(files.domain_path, files.instance_path, agent="noop").evaluate(env, episodes=1, seed=3)
    assert agent.episodes == 1 and agent.steps_left == 0
    assert stats["mean"] > noop["mean"]  # sysadmin 1: noop lets the network decay; rebooting pays


def test_an_observation_of_another_instance_is_a_clear_error(toy_files: tuple[Path, Path]) -> None:
    agent = PlannerAgent(*toy_files, agent="noop")
    with pytest.raises(UsageError, match=r"lacks state fluent on\(b2\) \(on___b2\)"):
        agent.sample_action({"on___b1": True})


ENUM_DATA = Path(__file__).resolve().parents[1] / "data" / "enum"


def test_enum_valued_observations_and_enum_arguments_cross_with_pyrddlgym_names() -> None:
    """pyRDDLGym observes an enum fluent as its value without the @ ('east') and grounds slew(@east) as
    slew___east: the agent reads the one and answers with the other, and pyRDDLGym's rewards are our R(s, a)."""
    domain, instance = ENUM_DATA / "compass_domain.rddl", ENUM_DATA / "compass_instance.rddl"
    env = pyRDDLGym.make(str(domain), str(instance))
    agent = PlannerAgent(domain, instance, agent="exact")
    mdp = agent.mdp
    state, _ = env.reset(seed=1)
    assert state["facing"] == "north" and agent.state_vector(state).tolist() == mdp.init_state.tolist()
    chosen, rewards, ours = set(), [], []
    for _ in range(env.horizon):
        action = agent.sample_action(state)
        chosen |= set(action)
        row = np.array([pyrddlgym_name(f) in action for f in mdp.action_fluents])
        index = int(np.flatnonzero((mdp.actions == row).all(axis=1))[0])
        ours.append(mdp.reward(agent.state_vector(state), index))
        state, reward, _, _, _ = env.step(action)
        rewards.append(reward)
    assert rewards == pytest.approx(ours)
    assert chosen & {"slew___east", "slew___west", "slew___north", "slew___south"}
    with pytest.raises(UsageError, match=r"gives facing the value 'up', which is not one of north, east"):
        agent.state_vector({**state, "facing": "up"})
