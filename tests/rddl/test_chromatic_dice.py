"""IPPC 2018 chromatic_dice (instances 1 and 5 of the optional ``rddlrepository`` package) compiles with the
decompositions made for it (``planner.rddl.decompose``: whole boolean conditions and chains of integer partial sums;
``planner.rddl.rewards.exclusive_pieces``: the reward's if-chain over exclusive ``assign-to`` actions as one term per
branch), and agrees with pyRDDLGym's simulator (``oracle_lifted``): legality at random states, per-variable
next-state frequencies within binomial tolerance, and the reward exactly under every legal action of random states
in the ``@assign`` phase, where each category's scoring rule is played."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog, repository
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, random_states

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")

NAMES = [f"ippc2018/chromatic_dice:{k}" for k in (1, 5)]
N_STATES, N_CANDIDATES, N_PAIRS, N_SAMPLES, N_ASSIGN_STATES = 8, 40, 6, 120, 12


@pytest.fixture(scope="module", params=NAMES)
def instance(request: pytest.FixtureRequest) -> tuple:
    mdp = catalog.load(request.param)
    files = catalog.find(request.param)
    return mdp, LiftedOracle(files.domain_path, files.instance_path, mdp)


def test_compiles_with_sum_chains_and_one_reward_term_per_category(instance: tuple) -> None:
    mdp, _ = instance
    sums = [j for j, name in enumerate(mdp.intermediate_names) if "~sum" in name]
    assert sums and all(mdp.intermediate_kinds[j] == "decomposition" for j in sums)
    assert max(int(mdp.extended_cardinality[mdp.n_states + j]) for j in sums) == 31  # five dice of 0..6 points
    assert sum(1 for term in mdp.rewards if "assign-to(@" in term.label) == 24
    assert max(t.table.size for t in (*mdp.transitions, *mdp.intermediates, *mdp.rewards)) < 1 << 24


def test_legality_and_transitions_agree_with_pyrddlgym(instance: tuple) -> None:
    mdp, oracle = instance
    rng = np.random.default_rng(11)
    pairs = []
    for state in random_states(mdp, N_STATES, rng):
        mask = mdp.legal_mask(state)
        for k in rng.choice(mdp.n_actions, size=N_CANDIDATES, replace=False).tolist():
            assert bool(mask[k]) == oracle.legal(state, mdp.actions[k]), (state.tolist(), mdp.action_name(k))
        legal = np.flatnonzero(mask)
        if legal.size:
            pairs.append((state, int(rng.choice(legal))))
    assert len(pairs) >= N_PAIRS
    for state, action in pairs[:N_PAIRS]:
        result = check_against_pyrddlgym(mdp, oracle, [state], [action], N_SAMPLES)
        assert result.ok, f"{int(result.failed.sum())} differ at {state.tolist()} under {mdp.action_name(action)}"


def test_rewards_of_every_category_are_exact(instance: tuple) -> None:
    mdp, oracle = instance
    rng = np.random.default_rng(12)
    phase = mdp.state_names.index("current-phase")
    assign = mdp.value_names[phase].index("@assign")
    scored = set()
    for state in random_states(mdp, N_ASSIGN_STATES + 1, rng)[1:]:
        state[phase] = assign
        for k in np.flatnonzero(mdp.legal_mask(state)).tolist():
            _, reward = oracle.step(state, k)
            assert np.isclose(mdp.reward(state, k), reward, rtol=1e-9, atol=1e-9), (state.tolist(),
                                                                                      mdp.action_name(k))
            if reward:
                scored.add(mdp.action_name(k))
    assert len(scored) >= 12, sorted(scored)
