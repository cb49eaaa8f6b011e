"""The reactivity-avoidance experiment's agents: SOGBOFA-LC* (open-loop optimum under the product approximation)
and perfect MAP, against brute force and on the paper's MDP."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.paper.inference import map_scores
from planner.paper.reactivity import LCStarAgent, MAPAgent, reactivity_mdp
from planner.paper.tables import flat_model
from planner.simulator import run_episode
from tests.agents.mdps import one_variable_mdp


@pytest.mark.parametrize("lam", [0.0, 0.7])
def test_map_scores_equal_brute_force(lam: float) -> None:
    mdp = one_variable_mdp(np.random.default_rng(0), n_values=3, n_actions=2, horizon=4)
    flat = flat_model(mdp)
    steps = 3
    for start in range(3):
        best = np.full(2, -np.inf)
        for actions in itertools.product(range(2), repeat=steps):
            for states in itertools.product(range(3), repeat=steps - 1):
                path = (start,) + states
                with np.errstate(divide="ignore"):
                    steps_taken = zip(actions[:-1], itertools.pairwise(path), strict=True)  # no move after the last
                    score = sum(np.log(flat.P[a, s, s2]) for a, (s, s2) in steps_taken)
                score += lam * sum(flat.R[s, a] for s, a in zip(path, actions, strict=True))
                best[actions[0]] = max(best[actions[0]], score)
        with np.errstate(divide="ignore"):
            scores = map_scores(np.log(flat.P), flat.R, start, steps, lam)
        np.testing.assert_allclose(scores, best, atol=1e-12)


def test_map_with_the_reward_reaches_the_goal_and_without_it_mostly_not() -> None:
    """With lambda > 0 MAP keeps the knob at 5 and jumps to the goal at the end (a probability-1 path); reward-blind
    (lambda = 0) every deterministic move ties and the random tie-break ends at the goal about 5/6 * 1/6 of the time
    (the paper's "about 0.13")."""
    mdp = reactivity_mdp()
    assert run_episode(mdp, MAPAgent(mdp, 1.0), 0).total == pytest.approx(1.0)
    blind = MAPAgent(mdp, 0.0)
    mean = np.mean([run_episode(mdp, blind, seed).total for seed in range(30)])
    assert 0.05 < mean < 0.3


@pytest.mark.slow
def test_lc_star_turns_the_knob_down() -> None:
    mdp = reactivity_mdp()
    episode = run_episode(mdp, LCStarAgent(mdp), 0)
    assert episode.total == pytest.approx(0.33)
    assert list(episode.actions[:5]) == [6] * 5
