"""IPPC 2018 cooperative_recon (the optional ``rddlrepository`` package): ``damaged'(?t)`` is
``Bernoulli(sum_{?a, ?x, ?y} HAS_TOOL(?a, ?t) * agent-at(?a, ?x, ?y) * DAMAGE_PROB(?x, ?y))``, above 1 where an agent
stands on two cells at once. The compiler clips such entries only where an invariant proved from the initial state
(at most one ``agent-at`` per agent, whose CPTs are not clipped) rules their states out, and names them in
``metadata["clipped"]``; on instances 1-3 that holds, and the compiled model agrees with pyRDDLGym's simulator on
states that respect the invariants (legality, next-state frequencies, rewards). Instance 5 is still blocked by a
legality factor over both agents' positions (named by the error)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import RDDLError, catalog, repository
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym
from tests.rddl.oracle_states import uniform_states

pytestmark = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                "installed (pip install -e '.[domains]'; make test installs it)")

N_STATES, N_CANDIDATES, N_PAIRS, N_SAMPLES = 8, 40, 6, 150


@pytest.mark.parametrize("index", [1, 3])
def test_clipped_only_where_an_invariant_rules_the_states_out(index: int) -> None:
    name = f"ippc2018/cooperative_recon:{index}"
    mdp = catalog.load(name)
    clipped = mdp.metadata["clipped"].split(" ; ")
    assert clipped and all(entry.startswith("damaged(") for entry in clipped)
    positions = [inv for inv in mdp.invariants if mdp.state_names[inv.members[0]].startswith("agent-at(")]
    assert positions
    for inv in positions:  # one group per agent
        assert len({mdp.state_names[m].split(",")[0] for m in inv.members}) == 1
    files = catalog.find(name)
    oracle = LiftedOracle(files.domain_path, files.instance_path, mdp)
    rng = np.random.default_rng(21)
    pairs = []
    for state in [mdp.init_state, *uniform_states(mdp, N_STATES - 1, rng)]:
        mask = mdp.legal_mask(state)
        for k in rng.choice(mdp.n_actions, size=min(N_CANDIDATES, mdp.n_actions), replace=False).tolist():
            assert bool(mask[k]) == oracle.legal(state, mdp.actions[k]), (state.tolist(), mdp.action_name(k))
        legal = np.flatnonzero(mask)
        pairs.append((state, int(rng.choice(legal))))
    for state, action in pairs[:N_PAIRS]:
        result = check_against_pyrddlgym(mdp, oracle, [state], [action], N_SAMPLES)
        assert result.ok, f"{int(result.failed.sum())} differ at {state.tolist()} under {mdp.action_name(action)}"


def test_instance_5_is_blocked_by_a_legality_factor_over_two_agents_positions() -> None:
    with pytest.raises(RDDLError, match=r"the legality factor \(~support-agent\(a00,a01\) .* reads 32 state fluents"):
        catalog.load("ippc2018/cooperative_recon:5")
