"""The IPPC 2018 instances that state-dependent legality lets compile (academic_advising, earth_observation,
manufacturer; instances 1 and 5 of the optional ``rddlrepository`` package) against pyRDDLGym: legality at random
states for candidates and non-candidate joint actions equals ``check_action_preconditions``, and the compiled
CPTs and rewards under actions legal there agree with its simulator (``oracle_lifted``: per-variable frequencies
within binomial tolerance, rewards exact)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog, repository
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, random_states

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")

NAMES = [f"ippc2018/{domain}:{k}" for domain in ("academic_advising", "earth_observation", "manufacturer")
         for k in (1, 5)]
N_STATES, N_CANDIDATES, N_OTHERS, N_SAMPLES = 6, 40, 20, 100


@pytest.mark.parametrize("name", NAMES)
def test_legality_and_dynamics_agree_with_pyrddlgym(name: str) -> None:
    mdp = catalog.load(name)
    files = catalog.find(name)
    oracle = LiftedOracle(files.domain_path, files.instance_path, mdp)
    rng = np.random.default_rng(13)
    states = random_states(mdp, N_STATES, rng)
    rows = {row.tobytes() for row in mdp.actions}
    n_fluents = len(mdp.action_fluents)
    checked_legal = checked_illegal = 0
    for state in states:
        mask = mdp.legal_mask(state)
        picks = rng.choice(mdp.n_actions, size=min(N_CANDIDATES, mdp.n_actions), replace=False)
        for k in picks.tolist():
            assert bool(mask[k]) == oracle.legal(state, mdp.actions[k]), (state.tolist(), mdp.action_name(k))
            checked_legal += int(mask[k])
        for _ in range(N_OTHERS):  # joint actions of 1-3 true fluents, most of them not candidates
            action = np.zeros(n_fluents, dtype=bool)
            action[rng.choice(n_fluents, size=int(rng.integers(1, 4)), replace=False)] = True
            if action.tobytes() not in rows:
                assert not oracle.legal(state, action), (state.tolist(), np.flatnonzero(action).tolist())
                checked_illegal += 1
    assert checked_legal > 0 and checked_illegal > 0
    legal_at_init = np.flatnonzero(mdp.legal_mask(mdp.init_state))
    actions = sorted(rng.choice(legal_at_init, size=min(4, legal_at_init.size), replace=False).tolist())
    result = check_against_pyrddlgym(mdp, oracle, [mdp.init_state], actions, N_SAMPLES)
    assert result.ok, f"{int(result.failed.sum())} of {result.n_stochastic + result.n_deterministic} differ"
