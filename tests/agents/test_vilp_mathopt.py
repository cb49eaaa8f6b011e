"""VI LP through MathOpt's GLOP (option ``stop_bounds``): the same optimum as pywraplp, and a re-solve stopped at its
floor still bounds every first action's LP value."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.vilp import BELOW_FLOOR, GlopModel, VILPAgent
from planner.agents.vilp_factors import build_layout
from planner.agents.vilp_model import build_model
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from tests.agents import mdps

NAMES = ("sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1")


@pytest.fixture(scope="module")
def instances() -> dict[str, FactoredMDP]:
    return {name: catalog.load(name) for name in NAMES}


def small_mdps() -> list[FactoredMDP]:
    return [mdps.random_factored_mdp(np.random.default_rng(seed)) for seed in range(3)]


def all_values(glop: GlopModel, marginals: np.ndarray) -> np.ndarray:
    """The LP value (without R(s, a)) of every row of ``marginals`` (N_a, sum of cardinalities), solved in order."""
    out = []
    for mu in marginals:
        status, value, _ = glop.solve(mu, None)
        assert status == 0
        out.append(value)
    return np.array(out)


@pytest.mark.parametrize("name", NAMES)
def test_mathopt_reaches_the_pywraplp_optimum_on_instances(instances: dict[str, FactoredMDP], name: str) -> None:
    """Warm re-solves of every first action (twice over: a cold chain, then warm from the last action) reach the same
    optimum in both back ends, with reduced costs that bound the other actions alike."""
    mdp = instances[name]
    marginals = VILPAgent(mdp, lookahead=5).next_marginals(mdp.init_state)
    model = build_model(mdp, build_layout(mdp), 5)
    plain, mathopt = GlopModel(model, "dual"), GlopModel(model, "dual", stop_bounds=True)
    assert mathopt.mathopt is not None and plain.mathopt is None
    for _ in range(2):
        expected, got = all_values(plain, marginals), all_values(mathopt, marginals)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)
    bound = got[-1] + (marginals - marginals[-1]) @ mathopt.reduced_costs()
    assert np.all(bound >= expected - 1e-6)


def test_mathopt_reaches_the_pywraplp_optimum_on_small_mdps() -> None:
    for mdp in small_mdps():
        marginals = VILPAgent(mdp, lookahead=4).next_marginals(mdp.init_state)
        model = build_model(mdp, build_layout(mdp), 4)
        cold = [GlopModel(model, "primal", stop_bounds=True).solve(mu, None)[1] for mu in marginals]
        np.testing.assert_allclose(all_values(GlopModel(model, "dual", stop_bounds=True), marginals), cold,
                                   rtol=0, atol=1e-8)
        np.testing.assert_allclose(all_values(GlopModel(model, "dual"), marginals), cold, rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", NAMES)
def test_a_stopped_solve_bounds_every_first_action(instances: dict[str, FactoredMDP], name: str) -> None:
    """A dual simplex re-solve stopped at a floor above its value keeps a dual objective between its LP value and the
    floor, and its reduced costs bound every other first action's LP value (weak duality)."""
    mdp = instances[name]
    marginals = VILPAgent(mdp, lookahead=5).next_marginals(mdp.init_state)
    model = build_model(mdp, build_layout(mdp), 5)
    values = all_values(GlopModel(model, "dual"), marginals)
    stopped = 0
    for b in np.argsort(values)[:5]:
        glop = GlopModel(model, "dual", stop_bounds=True)
        glop.solve(marginals[int(np.argmax(values))], None)
        floor = values[b] + 0.5 * (values.max() - values[b])
        status, nothing, _ = glop.solve(marginals[b], None, floor=floor)
        if status != BELOW_FLOOR:                # reached its optimum before the floor: nothing to check
            assert status == 0 and nothing == pytest.approx(values[b], abs=1e-8)
            continue
        stopped += 1
        assert np.isnan(nothing) and glop.stop_objective is not None
        without = GlopModel(model, "dual", best_start=True)      # MathOpt, but stop_bounds off: no bound kept
        without.solve(marginals[int(np.argmax(values))], None)
        assert without.solve(marginals[b], None, floor=floor)[0] == BELOW_FLOOR and without.stop_objective is None
        assert values[b] - 1e-6 <= glop.stop_objective < floor
        bound = glop.stop_objective + (marginals - marginals[b]) @ glop.reduced_costs()
        assert np.all(bound >= values - 1e-6)
    assert stopped > 0


@pytest.mark.parametrize("name", NAMES)
def test_stop_bounds_keep_every_choice(instances: dict[str, FactoredMDP], name: str) -> None:
    """Same actions and values as the pywraplp agent along a random trajectory, never more solves in total."""
    mdp = instances[name]
    rng = np.random.default_rng(0)
    plain = VILPAgent(mdp, lookahead=6, stop_bounds=False, best_start=False)
    stopping = VILPAgent(mdp, lookahead=6, stop_bounds=True, best_start=False)
    plain.reset(1), stopping.reset(1)
    state, solves = mdp.init_state, [0, 0]
    for t in range(6):
        assert stopping.act(state, 40 - t) == plain.act(state, 40 - t), f"{name} step {t}"
        assert stopping.last.converged is True
        assert stopping.last.value == pytest.approx(plain.last.value, abs=1e-8)
        solves[0] += plain.last.extra["solves"]
        solves[1] += stopping.last.extra["solves"]
        state = rng.integers(0, mdp.cardinality)
    assert solves[1] <= solves[0]


@pytest.mark.parametrize("name", NAMES)
def test_best_start_reaches_the_same_optima_from_the_lowest_bound(instances: dict[str, FactoredMDP],
                                                                  name: str) -> None:
    """With ``best_start`` every solve reaches the optimum of the default chain; the start it picks is the kept dual
    solution with the smallest bound, which is never below the LP value, and an old decision's are dropped."""
    from planner.agents import vilp_mathopt

    mdp = instances[name]
    marginals = VILPAgent(mdp, lookahead=5).next_marginals(mdp.init_state)
    model = build_model(mdp, build_layout(mdp), 5)
    expected = all_values(GlopModel(model, "dual"), marginals)
    glop = GlopModel(model, "dual", best_start=True)
    assert glop.mathopt is not None and glop.mathopt.best_start
    for decision in range(3):
        glop.decisions = decision
        for a in range(len(marginals)):
            mu = marginals[a][model.mu1_index]
            kept = glop.mathopt.kept
            bounds = [objective + reduced @ (mu - used) for _, objective, reduced, used, _ in kept]
            assert all(bound >= expected[a] - 1e-6 for bound in bounds)
            start = glop.mathopt.start_for(mu)
            if start is not None:
                assert bounds[start] == min(bounds)
            status, value, _ = glop.solve(marginals[a], None)
            assert status == 0 and value == pytest.approx(expected[a], abs=1e-8)
        assert {k[0] for k in glop.mathopt.kept} <= {decision - 1, decision}
        assert len(glop.mathopt.kept) <= vilp_mathopt.KEPT_SOLUTIONS


def test_best_start_keeps_every_choice(instances: dict[str, FactoredMDP]) -> None:
    mdp = instances["game_of_life_inst_mdp__1"]
    rng = np.random.default_rng(2)
    plain = VILPAgent(mdp, lookahead=6, stop_bounds=False, best_start=False)
    both = VILPAgent(mdp, lookahead=6, stop_bounds=True, best_start=True)
    plain.reset(1), both.reset(1)
    state = mdp.init_state
    for t in range(6):
        assert both.act(state, 40 - t) == plain.act(state, 40 - t), f"step {t}"
        assert both.last.value == pytest.approx(plain.last.value, abs=1e-8)
        state = rng.integers(0, mdp.cardinality)
