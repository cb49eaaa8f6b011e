"""The enum-valued CPFs of IPPC 2018 against pyRDDLGym's simulator: earth_observation and manufacturer, instances 1
and 5 (of the optional ``rddlrepository`` package).

Both domains compile as a whole with their state-dependent legality (``tests/rddl/test_legality_ippc2018.py``
checks that); here what the enum support decides, the CPTs (``Discrete``, enum comparisons, a ``Bernoulli`` as an
if-condition) and the reward terms, is compiled over noop and the single-fluent actions whatever the constraints say
(earth_observation forbids noop), and checked with ``oracle_lifted``: per-variable value frequencies within
binomial tolerance, rewards exact, at the initial state and random states.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.mdp import FactoredMDP
from planner.rddl import catalog, read_rddl, repository
from planner.rddl.compile import compile_rewards, compile_transition
from planner.rddl.ground import ground
from planner.rddl.parse import parse
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, random_states

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")

NAMES = [f"ippc2018/{domain}:{k}" for domain in ("earth_observation", "manufacturer") for k in (1, 5)]
N_STATES, N_ACTIONS, N_SAMPLES = 2, 4, 150


def relaxed_mdp(name: str) -> FactoredMDP:
    """Instance ``name`` with the flat actions noop and every single action fluent, whatever its constraints say."""
    files = catalog.find(name)
    task = ground(parse(read_rddl(files.domain_path), read_rddl(files.instance_path), str(files.domain_path),
                        str(files.instance_path)))
    n_fluents = len(task.action_names)
    actions = np.vstack([np.zeros((1, n_fluents), dtype=bool), np.eye(n_fluents, dtype=bool)])
    cards = task.cardinalities
    transitions = tuple(compile_transition(cpf, state, actions, None, None, None, cards, task.value_names[i])[0]
                        for i, (state, cpf) in enumerate(zip(task.state_names, task.cpfs, strict=True)))
    return FactoredMDP(name=task.instance, domain=task.domain, state_names=task.state_names, cardinality=cards,
                       action_fluents=task.action_names, actions=actions, transitions=transitions,
                       rewards=compile_rewards(task, actions), init_state=np.asarray(task.init_state),
                       horizon=task.horizon, value_names=task.value_names).validate()


@pytest.mark.parametrize("name", NAMES)
def test_enum_cpfs_and_rewards_agree_with_pyrddlgym(name: str) -> None:
    mdp = relaxed_mdp(name)
    assert any(mdp.value_names) and int(mdp.cardinality.max()) >= 3
    rng = np.random.default_rng(11)
    actions = [0, *sorted(rng.choice(np.arange(1, mdp.n_actions), size=min(N_ACTIONS, mdp.n_actions - 1),
                                     replace=False).tolist())]
    files = catalog.find(name)
    result = check_against_pyrddlgym(mdp, LiftedOracle(files.domain_path, files.instance_path, mdp),
                                     random_states(mdp, N_STATES, rng), actions, N_SAMPLES)
    assert result.ok, f"{int(result.failed.sum())} of {result.n_stochastic + result.n_deterministic} differ"
    assert result.n_stochastic > 0
