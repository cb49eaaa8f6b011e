"""bench/reachable_regret.py's backward induction over the reachable states against the flat model's."""

from __future__ import annotations

import numpy as np
import pytest

from bench.reachable_regret import ReachableOptimum
from tests.agents.mdps import expected_q, flat_model, random_factored_mdp


@pytest.mark.parametrize("seed", range(3))
def test_reachable_optimum_is_the_flat_optimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 2, 2), n_actions=3, max_parents=2, horizon=6)
    model = flat_model(mdp)
    opt = ReachableOptimum(mdp, chunk=3)                    # several chunks per layer
    assert len(opt.index) <= 16
    init = model.index(mdp.init_state)
    for steps in (1, 3, 6):
        exact = expected_q(model, steps)
        assert opt.V[steps][0] == pytest.approx(exact[init].max(), abs=1e-9)
        np.testing.assert_allclose(opt.q(np.asarray(mdp.init_state), steps), exact[init], atol=1e-9)


def test_only_boolean_mdps() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), cardinality=(2, 3), n_actions=2, horizon=3)
    with pytest.raises(ValueError, match="only boolean"):
        ReachableOptimum(mdp)
