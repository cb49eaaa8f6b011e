"""bench/reachable_regret.py's backward induction over the reachable states against the flat model's."""

from __future__ import annotations

import csv
from importlib import resources

import numpy as np
import pytest

from bench.reachable_regret import InvariantOptimum, ReachableOptimum, TooLarge
from client.results.tables import OPTIMA_FILE, ippc2011_exact_optima
from planner.rddl import catalog
from tests.agents.mdps import expected_q, flat_model, random_factored_mdp

RECOMPUTED_STATES = 50_000  # shipped reachable-state rows up to this many states are solved again in the default run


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


def test_invariant_optimum_has_the_reachable_optimums_q_on_visited_states() -> None:
    """The two sources of Q* for a regret agree on the states an episode visits (sysadmin_1: every state reachable,
    so both solve the same MDP; the exact agent by factored backward induction, the other over explicit
    transitions)."""
    mdp = catalog.load("sysadmin_inst_mdp__1")
    reachable, invariant = ReachableOptimum(mdp), InvariantOptimum(mdp)
    assert invariant.value0 == pytest.approx(reachable.value0, rel=1e-12)
    assert invariant.states == 2 ** mdp.n_states
    state = np.asarray(mdp.init_state)
    rng = np.random.default_rng(0)
    for t in range(0, mdp.horizon, 7):
        np.testing.assert_allclose(invariant.q(state, mdp.horizon - t), reachable.q(state, mdp.horizon - t),
                                   rtol=1e-12, atol=1e-9)
        state = rng.integers(0, 2, mdp.n_states)


def test_only_boolean_mdps() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0), cardinality=(2, 3), n_actions=2, horizon=3)
    with pytest.raises(ValueError, match="only boolean"):
        ReachableOptimum(mdp)


def test_outcome_limit_splits_the_expansion_without_changing_values() -> None:
    mdp = random_factored_mdp(np.random.default_rng(3), cardinality=(2,) * 5, n_actions=3, max_parents=2, horizon=5)
    whole = ReachableOptimum(mdp)
    split = ReachableOptimum(mdp, max_outcomes=1)                 # one state per expansion
    assert set(split.index) == set(whole.index)
    order = [split.index[k] for k in whole.index]
    np.testing.assert_allclose(split.V[:, order], whole.V, atol=1e-12)


def test_keys_of_more_than_one_word_round_trip() -> None:
    mdp = random_factored_mdp(np.random.default_rng(4), cardinality=(2,) * 70, n_actions=2, max_parents=1,
                              horizon=1, deterministic=True)
    opt = ReachableOptimum(mdp)
    assert opt.n_words == 2
    states = np.random.default_rng(5).integers(0, 2, size=(6, 70))
    np.testing.assert_array_equal(opt._unpack(opt._keys(opt._pack(states))), states)
    keys = list(opt.index)
    assert opt._keys(opt._pack(opt._unpack(keys))) == keys
    np.testing.assert_array_equal(opt._unpack(keys[:1])[0], mdp.init_state)


def test_limits_raise_too_large() -> None:
    walk = random_factored_mdp(np.random.default_rng(0), cardinality=(2,) * 6, n_actions=3, horizon=3,
                               deterministic=True)
    found = len(ReachableOptimum(walk).index)
    assert found > 2
    with pytest.raises(TooLarge, match="reachable states"):
        ReachableOptimum(walk, max_states=found - 1)
    with pytest.raises(TooLarge, match="transitions"):
        ReachableOptimum(walk, max_transitions=1)
    ReachableOptimum(walk, max_states=found)                     # exactly at the limit is allowed
    noisy = random_factored_mdp(np.random.default_rng(0), cardinality=(2,) * 6, n_actions=2, horizon=3)
    with pytest.raises(TooLarge, match="one state-action pair has 2\\^6 outcomes"):
        ReachableOptimum(noisy, max_states=63)


def shipped_reachable_rows() -> list[dict[str, str]]:
    text = (resources.files("client.results") / "data" / OPTIMA_FILE).read_text()
    return [row for row in csv.DictReader(text.splitlines()) if row["space"] == "reachable"]


@pytest.mark.parametrize("row", [r for r in shipped_reachable_rows() if int(r["states"]) <= RECOMPUTED_STATES],
                         ids=lambda r: f"{r['domain']}_{r['instance']}")
def test_shipped_reachable_optima_recomputed(row: dict[str, str]) -> None:
    opt = ReachableOptimum(catalog.load(f"{row['domain']}_inst_mdp__{row['instance']}"))
    assert len(opt.index) == int(row["states"])
    assert opt.V[-1][0] == pytest.approx(ippc2011_exact_optima()[(row["domain"], int(row["instance"]))],
                                         rel=1e-12, abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("row", [r for r in shipped_reachable_rows() if int(r["states"]) > RECOMPUTED_STATES],
                         ids=lambda r: f"{r['domain']}_{r['instance']}")
def test_shipped_reachable_optima_recomputed_large(row: dict[str, str]) -> None:
    test_shipped_reachable_optima_recomputed(row)


def smallest_shipped_invariant_rows() -> list[dict[str, str]]:
    """Per domain, the shipped row over the invariant-respecting states with the fewest of them."""
    text = (resources.files("client.results") / "data" / OPTIMA_FILE).read_text()
    smallest: dict[str, dict[str, str]] = {}
    for row in csv.DictReader(text.splitlines()):
        best = smallest.get(row["domain"])
        if row["space"] == "invariant" and (best is None or int(row["states"]) < int(best["states"])):
            smallest[row["domain"]] = row
    return list(smallest.values())


@pytest.mark.parametrize("row", smallest_shipped_invariant_rows(), ids=lambda r: f"{r['domain']}_{r['instance']}")
def test_reachable_optimum_equals_the_exact_agents_on_shipped_instances(row: dict[str, str]) -> None:
    """Two exact methods, over different state sets: the reachable states' optimum from the initial state is the one
    the exact agent's backward induction over every invariant-respecting state shipped."""
    opt = ReachableOptimum(catalog.load(f"{row['domain']}_inst_mdp__{row['instance']}"))
    assert len(opt.index) <= int(row["states"])
    assert opt.V[-1][0] == pytest.approx(float(row["optimum"]), rel=1e-12, abs=1e-9)
