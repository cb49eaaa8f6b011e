"""bench/hindsight_bound.py's forward search against every action sequence played out by the simulator."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from bench.hindsight_bound import HindsightOptimum, TooLarge
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator
from tests.agents.mdps import random_factored_mdp


def play(mdp: FactoredMDP, seed: int, actions: list[int]) -> float:
    """The return of ``actions`` played from the start by the simulator on ``seed``."""
    sim = Simulator(mdp, seed)
    state, total = sim.reset(), 0.0
    for t, a in enumerate(actions):
        state, reward = sim.step(state, a, t)
        total += reward
    return total


def every_return(mdp: FactoredMDP, seed: int) -> list[float]:
    """The return of every action sequence on ``seed``."""
    return [play(mdp, seed, list(actions)) for actions in itertools.product(range(mdp.n_actions), repeat=mdp.horizon)]


@pytest.mark.parametrize("mdp_seed", range(3))
def test_hindsight_optimum_is_the_best_action_sequence(mdp_seed: int) -> None:
    mdp = random_factored_mdp(np.random.default_rng(mdp_seed), cardinality=(2,) * 4, n_actions=3, max_parents=2,
                              horizon=5)
    opt = HindsightOptimum(mdp)
    for seed in range(4):
        totals = every_return(mdp, seed)
        best = max(totals)
        assert opt.value(seed) == pytest.approx(best, abs=1e-9)
        # a floor that some sequence reaches prunes without changing the optimum; one above it finds nothing
        assert opt.value(seed, floor=float(np.median(totals))) == pytest.approx(best, abs=1e-9)
        assert opt.value(seed, floor=best + 1e-3) is None


def test_no_traffic_episode_scores_above_its_hindsight_optimum() -> None:
    """A compiled instance (traffic_1, 16 actions) from a state with queues (20 steps of noop), cut to 8 steps: the
    optimum is above 50 random action sequences and noop, and a floor one of them reaches does not change it."""
    mdp = catalog.load("traffic_inst_mdp__1")
    sim = Simulator(mdp, 0)
    state = sim.reset()
    for t in range(20):
        state, _ = sim.step(state, 0, t)
    mdp = dataclasses.replace(mdp, horizon=8, init_state=state)
    rng = np.random.default_rng(0)
    opt = HindsightOptimum(mdp)
    for seed in range(2):
        played = [play(mdp, seed, rng.integers(mdp.n_actions, size=mdp.horizon).tolist()) for _ in range(50)]
        noop = play(mdp, seed, [0] * mdp.horizon)
        best = opt.value(seed)
        assert best is not None and best >= max(played) and best > noop
        assert opt.value(seed, floor=max(played)) == best


def test_too_many_states_is_an_error() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), cardinality=(2,) * 6, n_actions=4, horizon=6)
    with pytest.raises(TooLarge, match="above 2"):
        HindsightOptimum(mdp, max_states=2).value(0)


def test_only_boolean_mdps() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), cardinality=(2, 3), n_actions=2, horizon=3)
    with pytest.raises(ValueError, match="only boolean"):
        HindsightOptimum(mdp)
