"""Compiled CPTs and rewards against pyRDDLGym's simulator (an independent parser, grounder and evaluator).

For instances 1 and 10 of every IPPC 2011 domain: probe (state, legal action) pairs (states from random rollouts
of our simulator and uniform states respecting the invariants), sample next states with pyRDDLGym, and check
every next-state fluent's frequency against our CPT (binomial test, family-wise false-alarm rate
``FAMILY_ALPHA`` per check, deterministic entries must match every sample) and R(s, a) against pyRDDLGym's reward
on the same pre-transition state (see ``oracle_pyrddlgym``). Non-parents: for each probed variable, change random
non-parents of it in pyRDDLGym's input and check its next-state distribution still matches our CPT at the
original state. The larger samples run under ``-m slow``.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from planner.mdp import FactoredMDP, RewardTerm, Transition
from tests.rddl.oracle_instances import compiled, instance_names, oracle
from tests.rddl.oracle_pyrddlgym import Estimate, PyRDDLGymOracle
from tests.rddl.oracle_states import flip_non_parents, probe_pairs, satisfies_invariants
from tests.rddl.oracle_stats import FAMILY_ALPHA, binomial_pvalues, compare, two_sample_pvalues

DEFAULT = dict(n_rollout=60, n_uniform=60, n_samples=1000, n_flip_pairs=20, n_flip_vars=8, flip_samples=400)
LARGE = dict(n_rollout=250, n_uniform=250, n_samples=4000, n_flip_pairs=40, n_flip_vars=1000, flip_samples=500)
REWARD_RTOL, REWARD_ATOL = 1e-12, 1e-9


def our_p_true(mdp: FactoredMDP, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``P(x'_i = true | s, a)`` for every pair and variable: ``(P, n)`` from the compiled tables (their parents
    indexing the states extended by the deterministic intermediates of each pair)."""
    out = np.empty(states.shape, dtype=float)
    if mdp.intermediates:
        states = np.array([mdp.evaluate_intermediates(s, int(a)) for s, a in zip(states, actions, strict=True)])
    for i, tr in enumerate(mdp.transitions):
        index = tuple(states[:, p] for p in tr.parents) + (tr.action_class[actions],)
        out[:, i] = tr.table[index][..., 1]
    return out


def our_rewards(mdp: FactoredMDP, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    return np.array([mdp.reward(s, int(a)) for s, a in zip(states, actions, strict=True)])


def run_oracle(orc: PyRDDLGymOracle, mdp: FactoredMDP, states: np.ndarray, actions: np.ndarray,
               n_samples: int, rng: np.random.Generator) -> Estimate:
    """pyRDDLGym's estimate for our (states (P, n), flat action indices (P,)), with counts in our order."""
    cols = orc.state_columns(mdp.state_names)
    acols = orc.action_columns(mdp.action_fluents)
    their_states = np.zeros((len(states), len(orc.state_names)), dtype=bool)
    their_states[:, cols] = states.astype(bool)
    their_actions = np.zeros((len(states), len(orc.action_names)), dtype=bool)
    their_actions[:, acols] = mdp.actions[actions]
    est = orc.sample(their_states, their_actions, n_samples, rng)
    return Estimate(counts=est.counts[:, cols], n_samples=est.n_samples, reward=est.reward,
                    reward_spread=est.reward_spread)


def describe(mdp: FactoredMDP, states: np.ndarray, actions: np.ndarray, failed: np.ndarray, counts: np.ndarray,
             n: int, p: np.ndarray, limit: int = 5) -> str:
    rows = []
    for pair, var in np.argwhere(failed)[:limit]:
        on = [mdp.state_names[j] for j in np.flatnonzero(states[pair])]
        rows.append(f"  {mdp.state_names[var]}' under {mdp.action_name(int(actions[pair]))}: ours {p[pair, var]:.4f}, "
                    f"pyRDDLGym {counts[pair, var]}/{n}; true in s: {on[:12]}{'...' if len(on) > 12 else ''}")
    return f"{int(failed.sum())} mismatches in {mdp.name}:\n" + "\n".join(rows)


# ------------------------------------------------------------------------------------------ the harness itself
@pytest.mark.parametrize("name", instance_names((1,)))
def test_batched_oracle_matches_lifted_simulator(name: str) -> None:
    """The batched grounded oracle agrees with pyRDDLGym's ordinary lifted ``RDDLSimulator.step``."""
    orc = oracle(name)
    rng = np.random.default_rng(11)
    n_batched, n_lifted, n_pairs = 4000, 250, 3
    states = rng.random((n_pairs, len(orc.state_names))) < 0.3
    actions = np.zeros((n_pairs, len(orc.action_names)), dtype=bool)
    actions[np.arange(1, n_pairs), rng.integers(len(orc.action_names), size=n_pairs - 1)] = True
    batched = orc.sample(states, actions, n_batched, rng)
    lifted = [orc.lifted_counts(s, a, n_lifted, rng) for s, a in zip(states, actions, strict=True)]
    lifted_counts = np.array([c for c, _ in lifted])
    pvalues = two_sample_pvalues(batched.counts, n_batched, lifted_counts, n_lifted)
    assert np.all(pvalues >= FAMILY_ALPHA / pvalues.size), (name, np.argwhere(pvalues < FAMILY_ALPHA / pvalues.size))
    np.testing.assert_allclose(batched.reward, [r for _, r in lifted], rtol=REWARD_RTOL, atol=REWARD_ATOL)


def test_batched_oracle_detects_a_wrong_probability() -> None:
    """The statistical check has power: at the default sample size, probabilities in [0.2, 0.8] shifted by 0.1
    are flagged in most comparisons (while the unshifted ones pass)."""
    name = "sysadmin_inst_mdp__1"
    mdp, orc = compiled(name), oracle(name)
    rng = np.random.default_rng(3)
    states, actions = probe_pairs(mdp, 40, 40, rng)
    est = run_oracle(orc, mdp, states, actions, DEFAULT["n_samples"], rng)
    p = our_p_true(mdp, states, actions)
    assert compare(est.counts, est.n_samples, p).ok
    shifted = p.copy()
    stochastic = (p > 0.2) & (p < 0.8)
    shifted[stochastic] += 0.1
    assert stochastic.sum() >= 100
    assert compare(est.counts, est.n_samples, shifted).failed[stochastic].mean() > 0.5


def test_binomial_pvalues_are_valid_and_family_rate_is_bounded() -> None:
    """Under the null, P(p-value <= u) <= u (checked by simulation); the Bonferroni family fails at most alpha."""
    rng = np.random.default_rng(17)
    n = 300
    p = rng.choice([0.02, 0.3, 0.5, 0.9, 0.999], size=(400, 50))
    counts = rng.binomial(n, p)
    pvalues = binomial_pvalues(counts, n, p).ravel()
    for u in (0.01, 0.05, 0.2, 0.5):
        assert np.mean(pvalues <= u) <= u + 3 * np.sqrt(u / pvalues.size) + 1e-3
    alpha = 0.2
    families_failed = np.mean([not compare(c[None], n, q[None], alpha=alpha).ok
                               for c, q in zip(counts, p, strict=True)])
    assert families_failed <= alpha + 3 * np.sqrt(alpha / len(counts))
    assert not compare(np.array([[1, 300]]), n, np.array([[0.0, 1.0]])).ok  # deterministic entries are exact
    assert compare(np.array([[0, 300]]), n, np.array([[0.0, 1.0]])).ok


# ------------------------------------------------------------------------------------------------ the compiler
@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_names_init_and_header(name: str) -> None:
    mdp, orc = compiled(name), oracle(name)
    assert sorted(mdp.state_names) == sorted(orc.state_names)
    assert sorted(mdp.action_fluents) == sorted(orc.action_names)
    assert np.array_equal(mdp.init_state.astype(bool), orc.init_state[orc.state_columns(mdp.state_names)])
    assert (mdp.horizon, mdp.discount, mdp.max_nondef_actions) == (orc.horizon, orc.discount,
                                                                   orc.max_nondef_actions)
    # No shipped state-action constraint prunes beyond max-nondef-actions (elevators' "one action per elevator" is
    # implied by max-nondef-actions = 1 on its single-elevator instances; the others bound non-fluents or are
    # commented out): the legal flat actions are exactly the subsets of at most that many action fluents.
    n_f, k = len(mdp.action_fluents), orc.max_nondef_actions
    expected = {frozenset(c) for size in range(min(k, n_f) + 1) for c in itertools.combinations(range(n_f), size)}
    assert {frozenset(np.flatnonzero(row).tolist()) for row in mdp.actions} == expected
    assert len(mdp.actions) == len(expected)


def check_transitions_and_rewards(mdp: FactoredMDP, orc: PyRDDLGymOracle, n_rollout: int, n_uniform: int,
                                  n_samples: int, seed: int) -> None:
    name = mdp.name
    rng = np.random.default_rng(seed)
    states, actions = probe_pairs(mdp, n_rollout, n_uniform, rng)
    est = run_oracle(orc, mdp, states, actions, n_samples, rng)
    p = our_p_true(mdp, states, actions)
    result = compare(est.counts, n_samples, p)
    assert result.ok, describe(mdp, states, actions, result.failed, est.counts, n_samples, p)
    assert np.all(est.reward_spread == 0.0), f"pyRDDLGym's reward of {name} is not a function of (s, a)"
    ours = our_rewards(mdp, states, actions)
    bad = ~np.isclose(ours, est.reward, rtol=REWARD_RTOL, atol=REWARD_ATOL)
    assert not bad.any(), (f"{int(bad.sum())} reward mismatches in {name}, first: ours {ours[bad][0]}, "
                           f"pyRDDLGym {est.reward[bad][0]} under {mdp.action_name(int(actions[bad][0]))}")


def check_non_parents(mdp: FactoredMDP, orc: PyRDDLGymOracle, n_pairs: int, n_vars: int, n_samples: int,
                      seed: int) -> None:
    rng = np.random.default_rng(seed)
    states, actions = probe_pairs(mdp, n_pairs // 2, n_pairs - n_pairs // 2, rng)
    base_p = our_p_true(mdp, states, actions)
    flipped, flip_actions, probed, expected = [], [], [], []
    for pair in range(len(states)):
        for var in rng.permutation(mdp.n_states)[:n_vars]:
            changed = flip_non_parents(mdp, states[pair], int(var), rng)
            assert satisfies_invariants(mdp, changed)
            flipped.append(changed)
            flip_actions.append(actions[pair])
            probed.append(var)
            expected.append(base_p[pair, var])
    flipped_arr, flip_actions_arr = np.array(flipped), np.array(flip_actions)
    est = run_oracle(orc, mdp, flipped_arr, flip_actions_arr, n_samples, rng)
    mask = np.zeros(est.counts.shape, dtype=bool)
    mask[np.arange(len(probed)), probed] = True
    p = np.zeros(est.counts.shape)
    p[np.arange(len(probed)), probed] = expected
    result = compare(est.counts, n_samples, p, mask=mask)
    assert result.ok, "depends on a non-parent: " + describe(mdp, flipped_arr, flip_actions_arr, result.failed,
                                                             est.counts, n_samples, p)


@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_transitions_and_rewards(name: str) -> None:
    settings = DEFAULT
    check_transitions_and_rewards(compiled(name), oracle(name), settings["n_rollout"], settings["n_uniform"],
                                  settings["n_samples"], seed=1)


@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_transitions_ignore_non_parents(name: str) -> None:
    settings = DEFAULT
    check_non_parents(compiled(name), oracle(name), settings["n_flip_pairs"], settings["n_flip_vars"],
                      settings["flip_samples"], seed=2)


@pytest.mark.slow
@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_transitions_and_rewards_large(name: str) -> None:
    settings = LARGE
    check_transitions_and_rewards(compiled(name), oracle(name), settings["n_rollout"], settings["n_uniform"],
                                  settings["n_samples"], seed=101)


@pytest.mark.slow
@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_transitions_ignore_non_parents_large(name: str) -> None:
    settings = LARGE
    check_non_parents(compiled(name), oracle(name), settings["n_flip_pairs"], settings["n_flip_vars"],
                      settings["flip_samples"], seed=102)


def _drop_own_parent(mdp: FactoredMDP) -> FactoredMDP:
    """``mdp`` with every variable's own previous value removed from its parents (table averaged over it)."""
    transitions = []
    for i, tr in enumerate(mdp.transitions):
        if i in tr.parents:
            axis = tr.parents.index(i)
            tr = Transition(tuple(p for p in tr.parents if p != i), tr.action_class, tr.table.mean(axis=axis))
        transitions.append(tr)
    return dataclasses.replace(mdp, transitions=tuple(transitions)).validate()


def test_checks_detect_a_dropped_parent() -> None:
    """Both checks fail on a model that ignores a real parent (sysadmin: a computer's own state)."""
    name = "sysadmin_inst_mdp__1"
    broken = _drop_own_parent(compiled(name))
    with pytest.raises(AssertionError, match="depends on a non-parent"):
        check_non_parents(broken, oracle(name), 10, 4, 200, seed=5)
    with pytest.raises(AssertionError, match="mismatches in sysadmin_inst_mdp__1"):
        check_transitions_and_rewards(broken, oracle(name), 10, 10, 200, seed=5)


def test_checks_detect_a_wrong_reward() -> None:
    name = "elevators_inst_mdp__1"
    mdp = compiled(name)
    term = mdp.rewards[0]
    shifted = RewardTerm(term.parents, term.action_class, term.table + 1e-6, term.label)
    broken = dataclasses.replace(mdp, rewards=(shifted,) + mdp.rewards[1:]).validate()
    with pytest.raises(AssertionError, match="reward mismatches"):
        check_transitions_and_rewards(broken, oracle(name), 5, 5, 50, seed=6)


def test_elevators_one_action_per_elevator() -> None:
    """elevators instance 2 (two elevators, max-nondef-actions = 2): the domain's state-action constraint allows
    at most one action fluent per elevator, which pyRDDLGym 2.7 does not enforce; check it from the names."""
    mdp = compiled("elevators_inst_mdp__2")
    elevator_of = [name[name.index("(") + 1:-1] for name in mdp.action_fluents]
    n_f = len(mdp.action_fluents)
    expected = {frozenset(c) for size in range(3) for c in itertools.combinations(range(n_f), size)
                if len({elevator_of[f] for f in c}) == len(c)}
    assert len(set(elevator_of)) == 2
    assert {frozenset(np.flatnonzero(row).tolist()) for row in mdp.actions} == expected


@pytest.mark.slow
@pytest.mark.parametrize("name", instance_names(tuple(range(2, 10))))
def test_other_instances(name: str) -> None:
    """Instances 2..9 at the default sample sizes (multi-elevator and max-nondef-actions > 1 instances)."""
    mdp, orc = compiled(name), oracle(name)
    assert sorted(mdp.state_names) == sorted(orc.state_names)
    assert np.array_equal(mdp.init_state.astype(bool), orc.init_state[orc.state_columns(mdp.state_names)])
    check_transitions_and_rewards(mdp, orc, DEFAULT["n_rollout"], DEFAULT["n_uniform"], DEFAULT["n_samples"], seed=3)
    check_non_parents(mdp, orc, DEFAULT["n_flip_pairs"], DEFAULT["n_flip_vars"], DEFAULT["flip_samples"], seed=4)
