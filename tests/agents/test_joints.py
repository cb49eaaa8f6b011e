"""Outer-product joints (planner.agents.joints) against the gathered joints of planner.agents.marginals: the same
joints bit for bit and the same contraction, on groups with zero to five parents, several cardinalities, a batch."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.joints import JointGroup
from planner.agents.marginals import ForwardModel, _contract
from tests.agents.mdps import random_factored_mdp


@pytest.mark.parametrize("seed", range(3))
def test_joints_and_contraction_equal_the_gathered_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 4, 2, 3), n_actions=4, max_parents=5)
    model = ForwardModel(mdp)
    n_values, batch = model.n_values, 5
    mu = rng.random((batch, mdp.n_states, n_values)) * (np.arange(n_values) < mdp.cardinality[:, None])
    flat = np.ascontiguousarray(mu.reshape(batch, -1).T)
    groups = model.transition_groups + model.reward_groups
    assert {len(g.parent_cards) for g in groups} >= {0, 1, 5}
    for group in groups:
        joints, reference = JointGroup.build(group, n_values), _contract(group, flat, group.table)
        for side in (0, 1):
            np.testing.assert_array_equal(joints.joint(side, flat), reference.joints[side])
        np.testing.assert_allclose(joints.mixed(flat), reference.mixed, rtol=1e-12, atol=1e-12)
