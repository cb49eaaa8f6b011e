"""The forward pass for deterministic actions (planner.agents.plan_forward) against ForwardModel with one-hot action
distributions, on random MDPs (every action its own class) and on compiled instances whose factors share classes."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.marginals import ForwardModel
from planner.agents.plan_forward import PlanForwardModel
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from tests.agents.mdps import random_factored_mdp


def _cases() -> list[FactoredMDP]:
    rng = np.random.default_rng(3)
    return [random_factored_mdp(rng, cardinality=(2, 3, 2, 4), n_actions=5, max_parents=3),
            catalog.load("sysadmin_inst_mdp__1"), catalog.load("crossing_traffic_inst_mdp__1")]


def _random_marginals(rng: np.random.Generator, mdp: FactoredMDP, batch: int) -> np.ndarray:
    n_values = int(mdp.cardinality.max())
    logits = np.where(np.arange(n_values) < mdp.cardinality[:, None], rng.normal(size=(batch, mdp.n_states, n_values)),
                      -np.inf)
    mu = np.exp(logits - logits.max(axis=2, keepdims=True))
    return mu / mu.sum(axis=2, keepdims=True)


@pytest.mark.parametrize("case", range(3))
def test_steps_and_rewards_equal_the_one_hot_forward_pass(case: int) -> None:
    mdp = _cases()[case]
    model = ForwardModel(mdp)
    plans = PlanForwardModel(model)
    rng = np.random.default_rng(case)
    eye = np.eye(mdp.n_actions)
    for batch in (1, 7):
        mu = _random_marginals(rng, mdp, batch)
        flat = np.ascontiguousarray(mu.reshape(batch, -1).T)
        actions = rng.integers(mdp.n_actions, size=7)
        expected = model.step(mu, eye[actions]).reshape(7, -1).T
        np.testing.assert_allclose(plans.step(flat, actions), expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(plans.expected_reward(flat, actions), model.expected_reward(mu, eye[actions]),
                                   rtol=0, atol=1e-12)
    mu = _random_marginals(rng, mdp, 4)
    rewards, nxt = plans.branch(np.ascontiguousarray(mu.reshape(4, -1).T))
    every = np.tile(np.arange(mdp.n_actions), 4)
    repeated = np.repeat(mu, mdp.n_actions, axis=0)
    np.testing.assert_allclose(rewards.reshape(-1), model.expected_reward(repeated, eye[every]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(nxt, model.step(repeated, eye[every]).reshape(4 * mdp.n_actions, -1).T,
                               rtol=0, atol=1e-12)


def test_the_point_marginals_of_a_state() -> None:
    mdp = _cases()[0]
    flat = PlanForwardModel(ForwardModel(mdp)).point(mdp.init_state)
    assert flat.shape == (mdp.n_states * int(mdp.cardinality.max()), 1) and flat.flags.c_contiguous
    np.testing.assert_array_equal(flat.reshape(mdp.n_states, -1).argmax(axis=1), mdp.init_state)
