"""The IPPC 2018 domains with RDDL interm-fluents (push_your_luck: a 20-valued ``die-value`` per die;
red_finned_blue_eye: the 7-valued ``high-water-mark``), instances 1 and 5 of the optional ``rddlrepository`` package,
against pyRDDLGym's simulator (``oracle_lifted``): legality at random states equals ``check_action_preconditions``
for the candidates and other joint actions, and from the initial and random states under legal actions each
variable's next-state frequencies are within binomial tolerance of the compiled model (averaged over the
interm-fluents' values), every sampled next state is possible in it, and the rewards are exact."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog, repository
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, check_legality, random_states

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")

NAMES = [f"ippc2018/{domain}:{k}" for domain in ("push_your_luck", "red_finned_blue_eye") for k in (1, 5)]
N_STATES, N_CANDIDATES, N_OTHERS, N_SAMPLES, N_PAIRS = 12, 40, 20, 150, 8


@pytest.mark.parametrize("name", NAMES)
def test_interm_domains_agree_with_pyrddlgym(name: str) -> None:
    mdp = catalog.load(name)
    assert "interm" in mdp.intermediate_kinds
    files = catalog.find(name)
    oracle = LiftedOracle(files.domain_path, files.instance_path, mdp)
    rng = np.random.default_rng(17)
    states = random_states(mdp, N_STATES, rng)
    checked_legal = 0
    pairs: list[tuple[np.ndarray, int]] = []
    for state in states:
        mask, found_legal, _ = check_legality(mdp, oracle, state, rng, N_CANDIDATES, N_OTHERS)
        checked_legal += found_legal
        legal = np.flatnonzero(mask)
        if legal.size:
            pairs.append((state, int(rng.choice(legal))))
    assert checked_legal > 0
    for state, action in pairs[:N_PAIRS]:
        result = check_against_pyrddlgym(mdp, oracle, [state], [action], N_SAMPLES)
        assert result.ok, (f"{int(result.failed.sum())} of {result.n_stochastic + result.n_deterministic} differ at "
                           f"{state.tolist()} under {mdp.action_name(action)}")
