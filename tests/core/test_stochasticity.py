"""H_MDP, the paper's normalized entropy: against its definition over full states and flat actions, its limits,
action-class weighting, and game_of_life_1 from the noise probabilities in its RDDL file."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest

from planner.mdp import Transition
from planner.rddl import catalog
from planner.stochasticity import normalized_entropy, transition_entropy
from tests.agents.mdps import random_factored_mdp

RDDL = Path(__file__).resolve().parents[2] / "rddl_domains" / "ippc2011"


def _entropy_bits(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


@pytest.mark.parametrize("seed", range(3))
def test_equals_the_definition_over_full_states_and_flat_actions(seed: int) -> None:
    """sum_{i, x_t, a_t} H(P(x'_i | x_t, a_t)) / (N_e N_a N_s^N_e log N_s) on a binary MDP, states enumerated."""
    mdp = random_factored_mdp(np.random.default_rng(seed), cardinality=(2, 2, 2, 2), n_actions=3, max_parents=3)
    n, n_a = mdp.n_states, mdp.n_actions
    total = 0.0
    for state in itertools.product((0, 1), repeat=n):
        for a in range(n_a):
            dists = mdp.next_distributions(np.array(state), a)
            total += sum(_entropy_bits(dists[i, :2]) for i in range(n))
    assert normalized_entropy(mdp) == pytest.approx(total / (n * n_a * 2**n), abs=1e-12)


def test_limits_and_action_class_weights() -> None:
    deterministic = Transition((0,), np.array([0, 0, 1]), np.array([[[1.0, 0.0], [0.0, 1.0]],
                                                                    [[0.0, 1.0], [1.0, 0.0]]]))
    assert transition_entropy(deterministic) == 0.0
    # class 0 (two flat actions) uniform, class 1 (one flat action) deterministic: 2/3
    mixed = Transition((), np.array([0, 0, 1]), np.array([[1 / 3, 1 / 3, 1 / 3], [0.0, 0.0, 1.0]]))
    assert transition_entropy(mixed) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="no state variables"):
        normalized_entropy(random_factored_mdp(np.random.default_rng(0)), [])


def test_game_of_life_from_its_noise_probabilities() -> None:
    """Every cell's next value is Bernoulli(1 - noise) or Bernoulli(noise), whatever its neighbours and the action
    (set(cell) only selects the first): H_MDP = the mean over cells of H(noise) / log 2."""
    mdp = catalog.load("game_of_life_inst_mdp__1")
    text = (RDDL / "game_of_life" / "instance1.rddl").read_text()
    noise = {f"alive({x},{y})": float(p) for x, y, p in re.findall(r"NOISE-PROB\((\w+),(\w+)\)\s*=\s*([0-9.]+)", text)}
    cells = [_entropy_bits(np.array([noise[name], 1 - noise[name]])) for name in mdp.state_names]
    assert normalized_entropy(mdp) == pytest.approx(np.mean(cells), abs=1e-9)
