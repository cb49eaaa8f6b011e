"""Every agent chooses only among the actions legal in the current state (issue 13), on the hand-written guard
domain (``tests/data/legality``: preconditions that read the state, noop illegal at low power), from random states
and along whole episodes of the simulator (which refuses an illegal action)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.agents import build_agent
from planner.agents.exact import solver_for
from planner.mdp import FactoredMDP
from planner.rddl import compile_files
from planner.simulator import run_episode

DATA = Path(__file__).parent.parent / "data" / "legality"
AGENTS = ["noop", "random", "arollout", "exact", "vbp", "sogbofa", "vilp", "mfvi", "csvi", "thts"]
OPTIONS = {"noop": {}, "random": {}, "exact": {}, "thts": {"trials": 60}}


def _options(name: str) -> dict[str, int]:
    return OPTIONS.get(name, {"lookahead": 3})


@pytest.fixture(scope="module")
def guard() -> FactoredMDP:
    return compile_files(DATA / "guard_domain.rddl", DATA / "guard_instance.rddl")


@pytest.mark.parametrize("name", AGENTS)
def test_the_agent_picks_a_legal_action_in_random_states(guard: FactoredMDP, name: str) -> None:
    agent = build_agent(name, guard, **_options(name))
    rng = np.random.default_rng(5)
    low = guard.value_names[guard.state_names.index("power")].index("@low")
    states = [rng.integers(0, guard.cardinality) for _ in range(12)]
    states[0][guard.state_names.index("power")] = low  # noop illegal here
    for k, state in enumerate(states):
        agent.reset(k)
        action = agent.act(state, 4)
        assert guard.legal_mask(state)[action], (name, state.tolist(), guard.action_name(action))


@pytest.mark.parametrize("name", AGENTS)
def test_whole_episodes_are_legal(guard: FactoredMDP, name: str) -> None:
    agent = build_agent(name, guard, **_options(name))
    for seed in range(2):
        episode = run_episode(guard, agent, seed)
        for state, action in zip(episode.states[:-1], episode.actions, strict=True):
            assert guard.legal_mask(state)[action]


def test_exact_values_maximize_over_the_legal_actions_only(guard: FactoredMDP) -> None:
    """V_1(s) is the best immediate reward among the actions legal in s, not among all candidates: at low power
    (noop illegal) and with every room closed, fix is illegal too, so boost must be played."""
    solver = solver_for(guard)
    states = solver.space.states
    rewards = solver.rewards                                                       # (S, N_a)
    legal = guard.legal_mask(states)
    assert np.allclose(solver.value_table(1), np.where(legal, rewards, -np.inf).max(axis=1))
    assert (np.where(legal, rewards, -np.inf).max(axis=1) < rewards.max(axis=1)).any()
