"""The IPPC 2018 instances that state-dependent legality lets compile (academic_advising, earth_observation,
manufacturer; instances 1 and 5 of the optional ``rddlrepository`` package) against pyRDDLGym: legality at random
states for candidates and non-candidate joint actions equals ``check_action_preconditions``, and the compiled
CPTs and rewards under actions legal there agree with its simulator (``oracle_lifted``: per-variable frequencies
within binomial tolerance, rewards exact)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog, repository
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, check_legality, random_states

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
    checked_legal = checked_illegal = 0
    for state in states:
        _, legal, illegal = check_legality(mdp, oracle, state, rng, N_CANDIDATES, N_OTHERS)
        checked_legal += legal
        checked_illegal += illegal
    assert checked_legal > 0 and checked_illegal > 0
    legal_at_init = np.flatnonzero(mdp.legal_mask(mdp.init_state))
    actions = sorted(rng.choice(legal_at_init, size=min(4, legal_at_init.size), replace=False).tolist())
    result = check_against_pyrddlgym(mdp, oracle, [mdp.init_state], actions, N_SAMPLES)
    assert result.ok, f"{int(result.failed.sum())} of {result.n_stochastic + result.n_deterministic} differ"
