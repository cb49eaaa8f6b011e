"""The synthetic MDPs of Figure 2 and the exact types of inference: the generator hits the requested entropy, the
bound ordering of the paper holds on every MDP of a batch (with equalities for deterministic dynamics), each type
equals a brute-force enumeration, the planners' bounds bound, and bad inputs are named."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp

from planner.agents.exact import ExactSolver
from planner.agents.vilp import VILPAgent
from planner.paper.inference import TYPES, conformant_scores, pure_planning_types
from planner.paper.study import METHODS, binned, draw, evaluate
from planner.paper.synthetic import generate
from planner.stochasticity import normalized_entropy

TOL = 1e-9


def batch(count: int = 40, entities: int = 3) -> list:
    """Entropies spread over [0, 1], both ends included."""
    rng = np.random.default_rng(0)
    targets = np.concatenate([[0.0, 1.0], np.linspace(0.01, 0.99, count - 2)])
    return [generate(rng, float(h), entities=entities) for h in targets]


def test_generator_hits_the_requested_entropy() -> None:
    rng = np.random.default_rng(1)
    for target in (0.0, 0.02, 0.3, 0.77, 1.0):
        mdp = generate(rng, target)
        assert mdp.entropy == pytest.approx(target, abs=1e-9)
        factored = mdp.to_factored()
        assert normalized_entropy(factored, range(mdp.n_entities)) == pytest.approx(mdp.entropy, abs=1e-12)
        np.testing.assert_allclose(mdp.tables.sum(axis=-1), 1.0)
    assert generate(rng, 0.0).tables.max(axis=-1).min() == 1.0          # deterministic
    np.testing.assert_allclose(generate(rng, 1.0).tables, 0.5)          # uniform


def test_generator_is_seeded() -> None:
    a, b = draw(7, 3, 4, 4), draw(7, 3, 4, 4)
    np.testing.assert_array_equal(a.tables, b.tables)
    np.testing.assert_array_equal(a.init_state, b.init_state)
    assert not np.array_equal(a.tables, draw(8, 3, 4, 4).tables)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"entropy": 1.5}, "must be in \\[0, 1\\]"),
    ({"entropy": -0.1}, "must be in \\[0, 1\\]"),
    ({"entropy": float("nan")}, "must be in \\[0, 1\\]"),
    ({"entropy": 0.5, "entities": 11}, "2048 joint states, too many to enumerate"),
    ({"entropy": 0.5, "horizon": 14}, "action sequences, too many to enumerate"),
    ({"entropy": 0.5, "entities": 1}, "two parent entities"),
    ({"entropy": 0.5, "horizon": 1}, "at least 2 time steps"),
])
def test_bad_generator_input_is_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        generate(np.random.default_rng(0), **kwargs)


def test_bound_ordering_holds_on_every_mdp_of_a_batch() -> None:
    """MAP <= MMAP <= planning <= marginal and marginal^U <= MMAP, overall and for every first action; MAP = MMAP =
    planning when the dynamics are deterministic (and the goal reachable)."""
    for mdp in batch():
        P, goal, start = mdp.joint()
        types = pure_planning_types(P, goal, start, mdp.horizon)
        v = {name: t.value for name, t in types.items()}
        assert v["map"] <= v["mmap"] + TOL and v["mmap"] <= v["planning"] + TOL
        assert v["planning"] <= v["marginal"] + TOL and v["marginal_u"] <= v["mmap"] + TOL
        f = {name: t.first for name, t in types.items()}
        assert np.all(f["map"] <= f["mmap"] + TOL) and np.all(f["mmap"] <= f["planning"] + TOL)
        assert np.all(f["planning"] <= f["marginal"] + TOL)
        if mdp.entropy == 0.0 and np.isfinite(v["planning"]):
            assert v["map"] == pytest.approx(v["planning"], abs=TOL)
            assert v["mmap"] == pytest.approx(v["planning"], abs=TOL)


def _trajectories(mdp):
    """Every (action sequence, state sequence x_2..x_T) with its probability and whether it ends at the goal."""
    P, goal, start = mdp.joint()
    S, T = P.shape[1], mdp.horizon
    for actions in itertools.product(range(mdp.n_actions), repeat=T - 1):
        for states in itertools.product(range(S), repeat=T - 1):
            path = (start,) + states
            moves = zip(actions, itertools.pairwise(path), strict=True)
            yield actions, float(np.prod([P[a, s, s2] for a, (s, s2) in moves])), bool(goal[path[-1]])


@pytest.mark.parametrize("target", [0.0, 0.2, 0.6])
def test_types_equal_brute_force_enumeration(target: float) -> None:
    mdp = generate(np.random.default_rng(2), target, entities=2, horizon=4)
    P, goal, start = mdp.joint()
    types = pure_planning_types(P, goal, start, mdp.horizon)
    rows = list(_trajectories(mdp))
    with np.errstate(divide="ignore"):
        assert types["map"].value == pytest.approx(np.log(max(p for _, p, g in rows if g)), abs=1e-12)
        assert types["marginal"].value == pytest.approx(np.log(sum(p for _, p, g in rows if g)), abs=1e-12)
        per_sequence = {}
        for actions, p, g in rows:
            per_sequence[actions] = per_sequence.get(actions, 0.0) + p * g
        assert types["mmap"].value == pytest.approx(np.log(max(per_sequence.values())), abs=1e-12)
        assert types["marginal_u"].value == pytest.approx(
            logsumexp(np.log(list(per_sequence.values()))) - 3 * np.log(mdp.n_actions), abs=1e-12)
    # planning against the generic exact solver on the factored MDP with its clock
    factored = mdp.to_factored()
    q = ExactSolver(factored).q_values(factored.init_state, mdp.horizon)
    np.testing.assert_allclose(np.exp(types["planning"].first), q, atol=1e-12)


def test_planner_bounds_bound_the_utility() -> None:
    """VI LP (lambda -> 0) and VI CVX (lambda = 1) are upper bounds of the exact utility for every first action;
    SOGBOFA-LC* with deterministic dynamics is exact (the product approximation of a point mass)."""
    from planner.paper import vi_cvx

    cvx = vi_cvx.ConcaveBound(3, 4, 2) if vi_cvx.available() else None
    for mdp in batch(12):
        P, goal, start = mdp.joint()
        planning = pure_planning_types(P, goal, start, mdp.horizon)["planning"].first
        factored = mdp.to_factored()
        lp, _ = VILPAgent(factored).lp_values(factored.init_state, mdp.horizon, None, skip_ties=False, prune=False)
        assert np.all(lp >= np.exp(planning) - 1e-7)
        if cvx is not None:
            assert np.all(cvx.bound(mdp) >= planning - 1e-5)            # the solver's tolerance
        if mdp.entropy == 0.0:
            lc = conformant_scores(factored, factored.init_state, mdp.horizon)
            np.testing.assert_allclose(lc, np.exp(planning), atol=1e-12)


def test_vi_cvx_bounds_the_utility() -> None:
    pytest.importorskip("cvxpy")
    pytest.importorskip("clarabel")
    from planner.paper.vi_cvx import ConcaveBound

    cvx = ConcaveBound(3, 4, 2)
    for mdp in batch(10):
        P, goal, start = mdp.joint()
        planning = pure_planning_types(P, goal, start, mdp.horizon)["planning"]
        bound = cvx.bound(mdp)
        assert np.all(np.isfinite(bound))
        assert np.all(bound >= planning.first - 1e-5) and bound.max() <= 1e-5
    with pytest.raises(ValueError, match="built for shape"):
        cvx.bound(generate(np.random.default_rng(0), 0.5, entities=4))


def test_study_row_of_one_mdp() -> None:
    mdp = draw(3, 0, 3, 4)
    row = evaluate(mdp, 3, 1.0, None)
    assert row["planning_error"] == 0.0 and row["planning_advantage"] == 0.0
    for name in METHODS:
        if name == "vi_cvx":
            assert f"{name}_estimate" not in row
            continue
        assert np.isfinite(row[f"{name}_estimate"]) and row[f"{name}_advantage"] <= 1e-12
    for name in ("map", "mmap", "marginal_u"):
        assert row[f"{name}_error"] <= 1e-9
    assert row["marginal_error"] >= -1e-9 and row["vilp_error"] >= -1e-7
    assert set(TYPES) <= {m for m in METHODS}


def test_binned_means_and_standard_errors() -> None:
    entropy = np.array([0.05, 0.06, 0.4, 0.99, 1.0, 0.55])
    values = np.array([1.0, 3.0, 2.0, 5.0, 7.0, np.nan])
    centres, means, errors, counts = binned(entropy, values, 2)
    np.testing.assert_allclose(centres, [0.25, 0.75])
    np.testing.assert_array_equal(counts, [3, 2])
    np.testing.assert_allclose(means, [2.0, 6.0])
    np.testing.assert_allclose(errors, [1.0 / np.sqrt(3) * 1.0, 1.0 / np.sqrt(2) * np.sqrt(2)])
