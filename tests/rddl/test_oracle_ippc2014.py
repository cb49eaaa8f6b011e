"""The pyRDDLGym oracle of the IPPC 2011 compilation (``test_oracle``), on instances 1 and 5 of every IPPC 2014
domain of the optional ``rddlrepository`` package: names, initial state and header; next-state frequencies within
binomial tolerance, rewards exact; non-parents ignored; legality agrees with pyRDDLGym's action preconditions.

triangle_tireworld 3-10 compile only with intermediate variables (``hasspare``'s CPF, an OR over every location,
is decomposed, ``planner.rddl.decompose``): pyRDDLGym sees the original CPF, we the chain, and their transitions are
checked on every one of them. What cannot be checked is named, not skipped silently: pyRDDLGym 2.7's grounder cannot
ground tamarisk (a free parameter outside a pvariable), so the batched oracle has no model of it.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.rddl import RDDLError, repository
from tests.rddl.oracle_instances import compiled, oracle
from tests.rddl.test_oracle import DEFAULT, check_non_parents, check_transitions_and_rewards

pytestmark = [pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                 "installed (pip install -e '.[domains]'; make test installs it)"),
              pytest.mark.filterwarnings("ignore:State-action constraints are not implemented")]

DOMAINS = ("academic_advising", "crossing_traffic", "elevators", "skill_teaching", "tamarisk", "traffic",
           "triangle_tireworld", "wildfire")
NAMES = [f"ippc2014/{domain}:{k}" for domain in DOMAINS for k in (1, 5)]
DOES_NOT_COMPILE: dict[str, str] = {}
DECOMPOSED = [f"ippc2014/triangle_tireworld:{k}" for k in range(3, 11)]
NO_ORACLE = {"ippc2014/tamarisk": "pyRDDLGym 2.7's grounder cannot ground tamarisk's free parameters"}
# pyRDDLGym 2.7 ignores state-action-constraints (it warns so): where a domain has some, its legality is checked
# from our side only (elevators: at most one action fluent per elevator, as in test_oracle)
IGNORED_CONSTRAINTS = {"ippc2014/elevators"}


def checked(name: str) -> str:
    """``name`` if the oracle can check it, else the test skips naming why (or fails if that reason went away)."""
    if name in DOES_NOT_COMPILE:
        with pytest.raises(RDDLError, match=DOES_NOT_COMPILE[name]):
            compiled(name)
        pytest.skip(f"{name} does not compile yet: {DOES_NOT_COMPILE[name]}")
    domain = name.split(":")[0]
    if domain in NO_ORACLE:
        assert compiled(name).n_states > 0
        pytest.skip(NO_ORACLE[domain])
    return name


@pytest.mark.parametrize("name", NAMES)
def test_names_init_header_and_legality(name: str) -> None:
    mdp, orc = compiled(checked(name)), oracle(name)
    assert sorted(mdp.state_names) == sorted(orc.state_names)
    assert sorted(mdp.action_fluents) == sorted(orc.action_names)
    assert np.array_equal(mdp.init_state.astype(bool), orc.init_state[orc.state_columns(mdp.state_names)])
    assert (mdp.horizon, mdp.discount, mdp.max_nondef_actions) == (orc.horizon, orc.discount, orc.max_nondef_actions)
    cols = orc.action_columns(mdp.action_fluents)
    ours = {frozenset(np.flatnonzero(row).tolist()) for row in mdp.actions}
    n_f, k = len(mdp.action_fluents), mdp.max_nondef_actions
    candidates = [frozenset(c) for size in range(min(k, n_f) + 1) for c in itertools.combinations(range(n_f), size)]
    theirs = set()
    for candidate in candidates:
        action = np.zeros(len(orc.action_names), dtype=bool)
        action[cols[sorted(candidate)]] = True
        if orc.legal(action):
            theirs.add(candidate)
    assert ours <= theirs and len(ours) == len(mdp.actions)
    if name.split(":")[0] in IGNORED_CONSTRAINTS:
        elevator_of = [f[f.index("(") + 1:].split(",")[0].rstrip(")") for f in mdp.action_fluents]
        assert ours == {c for c in theirs if len({elevator_of[f] for f in c}) == len(c)}
    else:
        assert ours == theirs


@pytest.mark.parametrize("name", NAMES)
def test_transitions_and_rewards(name: str) -> None:
    check_transitions_and_rewards(compiled(checked(name)), oracle(name), DEFAULT["n_rollout"], DEFAULT["n_uniform"],
                                  DEFAULT["n_samples"], seed=1)


@pytest.mark.parametrize("name", NAMES)
def test_transitions_ignore_non_parents(name: str) -> None:
    check_non_parents(compiled(checked(name)), oracle(name), DEFAULT["n_flip_pairs"], DEFAULT["n_flip_vars"],
                      DEFAULT["flip_samples"], seed=2)


@pytest.mark.parametrize("name", DECOMPOSED)
def test_decomposed_transitions_and_rewards(name: str) -> None:
    """triangle_tireworld 3-10: compiled with intermediates, checked against pyRDDLGym on the original CPFs."""
    mdp = compiled(name)
    assert mdp.n_intermediates > 0 and any(p >= mdp.n_states for tr in mdp.transitions for p in tr.parents)
    check_transitions_and_rewards(mdp, oracle(name), DEFAULT["n_rollout"], DEFAULT["n_uniform"], DEFAULT["n_samples"],
                                  seed=1)
