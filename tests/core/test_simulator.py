"""Simulator: rddlsim semantics, common random numbers, replay."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents import build_agent
from planner.mdp import FactoredMDP
from planner.simulator import Simulator, run_episode
from tests.agents.mdps import build_mdp, random_factored_mdp


def test_same_seed_replays_the_same_trajectory() -> None:
    mdp = random_factored_mdp(np.random.default_rng(5), horizon=20)
    a = run_episode(mdp, build_agent("random", mdp), seed=11)
    b = run_episode(mdp, build_agent("random", mdp), seed=11)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
    assert a.total == b.total
    c = run_episode(mdp, build_agent("random", mdp), seed=12)
    assert not np.array_equal(a.states, c.states)


def test_uniforms_depend_only_on_seed_and_step() -> None:
    mdp = random_factored_mdp(np.random.default_rng(5))
    sim1, sim2 = Simulator(mdp, 4), Simulator(mdp, 4)
    # different actions on the same step still use the same uniforms
    s = sim1.reset()
    n0, _ = sim1.step(s, 0, 2)
    n1, _ = sim2.step(s, 1, 2)
    assert np.array_equal(sim1.uniforms(2), sim2.uniforms(2))
    # the same action from the same state at the same step gives the same successor, whatever happened before
    again, _ = Simulator(mdp, 4).step(s, 0, 2)
    assert np.array_equal(n0, again)
    assert not np.array_equal(sim1.uniforms(2), Simulator(mdp, 5).uniforms(2))


def test_reward_is_read_on_the_pre_transition_state_and_action() -> None:
    # x0 flips deterministically every step; reward = 10 * x0 + (action 1 costs 1)
    flip = np.zeros((2, 2, 2))
    flip[0, :, 1] = flip[1, :, 0] = 1.0
    reward = np.array([[0.0, -1.0], [10.0, 9.0]])
    mdp = build_mdp("flip", [2], [(0,)], [flip], [((0,), reward)], 2, [0], horizon=5)
    episode = run_episode(mdp, build_agent("noop", mdp), seed=0)
    assert episode.rewards.tolist() == [0.0, 10.0, 0.0, 10.0, 0.0]
    assert episode.states[:, 0].tolist() == [0, 1, 0, 1, 0, 1]
    assert len(episode.actions) == mdp.horizon


def test_sampling_frequencies_match_the_table() -> None:
    probs = np.array([0.1, 0.6, 0.3])
    table = np.broadcast_to(probs, (3, 1, 3)).copy()
    mdp = build_mdp("cat", [3], [(0,)], [table], [((0,), np.zeros((3, 1)))], 1, [0], horizon=1)
    n = 6000
    counts = np.bincount([Simulator(mdp, seed).step([0], 0, 0)[0][0] for seed in range(n)], minlength=3)
    # each count within 4.5 binomial standard deviations (false alarm < 1e-5 per cell)
    assert np.all(np.abs(counts - n * probs) <= 4.5 * np.sqrt(n * probs * (1 - probs)))


def test_a_k_valued_variable_draws_one_uniform_like_a_boolean() -> None:
    # x0, x2 boolean coins; x1 boolean in one MDP and 3-valued in the other: x0 and x2 see the same uniforms (one per
    # variable and step, whatever its cardinality), so their successors agree seed by seed
    def coins(middle: int) -> FactoredMDP:
        coin = np.full((1, 2), 0.5)
        three = np.full((1, 3), 1 / 3)
        tables = [coin, three if middle == 3 else coin, coin]
        return build_mdp(f"coins{middle}", [2, middle, 2], [(), (), ()], tables,
                         [((), np.zeros(1))], 1, [0, 0, 0], horizon=1)

    two, three = coins(2), coins(3)
    for seed in range(200):
        a, _ = Simulator(two, seed).step([0, 0, 0], 0, 0)
        b, _ = Simulator(three, seed).step([0, 0, 0], 0, 0)
        assert (a[0], a[2]) == (b[0], b[2])
        u = Simulator(three, seed).uniforms(0)[1]
        assert b[1] == int(u >= 1 / 3) + int(u >= 2 / 3)  # inverse CDF of the 3-valued variable


def test_bad_steps_raise_clear_errors() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), horizon=3)
    sim = Simulator(mdp, 0)
    s = sim.reset()
    with pytest.raises(ValueError, match="illegal action index 3"):
        sim.step(s, 3, 0)
    with pytest.raises(ValueError, match="outside the horizon"):
        sim.step(s, 0, 3)
    with pytest.raises(ValueError, match="shape"):
        sim.step(s[:2], 0, 0)
    with pytest.raises(ValueError, match="seed"):
        Simulator(mdp, -1)
