"""VBP's sweep schedule (the paper's), its stopping rules and read-out, against the exact recursions and the flooding
schedule; the presets; and the decisions of the paper's own code (tests/data/reference_vbp/).

The sweep solves one slice at a time with its slice messages fixed; its fixed points are the flooding schedule's,
so on a one-variable MDP (a tree) it is exact, and on loopy factored MDPs both schedules reach the same fixed point
where it is unique (eps = 1, sum-product on a small graph).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from planner.agents import build_agent
from planner.agents.vbp import VBPAgent
from planner.rddl import catalog
from tests.agents.mdps import exponential_q, flat_model, one_variable_mdp, random_factored_mdp

REFERENCE = Path(__file__).resolve().parent.parent / "data" / "reference_vbp" / "decisions_lookahead4.csv"

SWEEP_EXACT = {"preset": "paper", "normalize": False, "tol": 1e-9, "inner_tol": 1e-12, "iterations": 300,
               "damping": 0.5, "readout": "last"}


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("eps", [1.0, 0.2])
def test_sweep_at_fixed_eps_matches_smoothed_recursion(seed: int, eps: float) -> None:
    rng = np.random.default_rng(seed)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=6)
    flat, lam = flat_model(mdp), 0.4
    agent = VBPAgent(mdp, lookahead=5, lam=lam, **{**SWEEP_EXACT, "anneal": 0, "min_eps": eps})
    for state in range(4):
        action = agent.act([state], 6)
        q = exponential_q(flat, 5, lam, eps)[flat.index([state])]
        assert action == int(np.argmax(q))
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-7)
        assert agent.last.converged


@pytest.mark.parametrize("seed", range(2))
def test_paper_preset_anneals_to_the_recursion_at_its_final_eps(seed: int) -> None:
    """The preset's own schedule (eps from 1 to 0.01 over 248 outer iterations, damping 0.9) ends at the exact
    eps = 0.01 recursion of a one-variable MDP."""
    rng = np.random.default_rng(seed + 5)
    mdp = one_variable_mdp(rng, n_values=3, n_actions=3, horizon=5)
    flat = flat_model(mdp)
    agent = VBPAgent(mdp, lookahead=4, preset="paper", normalize=False, tol=1e-9, iterations=2000)
    action = agent.act(mdp.init_state, 5)
    q = exponential_q(flat, 4, 0.3, 0.01)[flat.index(mdp.init_state)]
    assert agent.last.extra["eps"] == pytest.approx(0.01)
    assert agent.last.converged and agent.last.iterations > 248
    assert action == int(np.argmax(q))
    assert agent.last.value == pytest.approx(q[action] / 0.3, abs=1e-5)


@pytest.mark.parametrize("seed", range(2))
def test_sweep_and_flood_reach_the_same_sum_product_fixed_point(seed: int) -> None:
    rng = np.random.default_rng(seed + 30)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, horizon=6)
    fixed = {"anneal": 0, "min_eps": 1.0, "normalize": False, "lam": 0.5}
    sweep = VBPAgent(mdp, lookahead=4, **{**SWEEP_EXACT, **fixed, "inner_iterations": 10})
    flood = VBPAgent(mdp, lookahead=4, schedule="flood", damping=0.5, tol=1e-12, iterations=3000, **fixed)
    for agent in (sweep, flood):
        agent.act(mdp.init_state, 6)
        assert agent.last.converged
    assert sweep.last.value == pytest.approx(flood.last.value, abs=1e-6)
    np.testing.assert_allclose(sweep.kernel.action_scores(sweep._previous) - flood.kernel.action_scores(
        flood._previous), 0.0, atol=1e-6)


@pytest.mark.parametrize("schedule", [
    {"preset": "paper", "anneal": 5, "readout": "last", "inner_iterations": 4},
    {"schedule": "flood", "anneal": 5, "inner_iterations": 1, "damping": 0.5},
])
def test_stops_at_the_first_final_eps_iteration_within_tol(schedule: dict[str, object]) -> None:
    """Both schedules reach the final eps at iteration 6 (one eps step per outer iteration or per update) and stop
    at the first iteration from there whose change is at most ``tol``."""
    rng = np.random.default_rng(4)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 2), n_actions=3, horizon=6)
    free = VBPAgent(mdp, lookahead=4, **{**schedule, "iterations": 14, "tol": 0.0})
    if schedule.get("preset") == "paper":
        assert free.slice_solve() != free.kernel.solve_slice      # binary variables: the fused slice solve
    free.act(mdp.init_state, 6)
    changes = free._previous.changes
    assert len(changes) == 14 and not free.last.converged
    tol = float(np.median(changes[5:]))
    expected = next(k for k in range(6, 15) if changes[k - 1] <= tol)
    agent = VBPAgent(mdp, lookahead=4, **{**schedule, "iterations": 14, "tol": tol})
    agent.act(mdp.init_state, 6)
    assert agent.last.iterations == expected and agent.last.converged
    assert agent._previous.changes == changes[:expected]


@pytest.mark.parametrize(("seed", "anneal", "hold"), [(21, 12, 3), (21, 12, 4), (1, 8, 3)])
def test_hold_stops_once_the_action_held_at_the_final_eps(seed: int, anneal: int, hold: int) -> None:
    """Undamped flooding at a low final eps makes the slice-0 argmax alternate (as on elevators_1 at lookahead 9):
    hold=H stops at the first update from the final eps (update anneal + 1) whose argmax is the one of the H - 1
    updates before it, and decides from that update's messages; where the argmax never holds (seed 1) the run lasts
    ``iterations`` updates. The cases are chosen so that the stop is not the first final-eps update."""
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, horizon=6)
    schedule = {"anneal": anneal, "iterations": 40, "tol": 0.0, "damping": 0.0, "normalize": False, "lam": 2.0}
    free = VBPAgent(mdp, lookahead=4, **schedule)
    best: list[int] = []
    free.on_update = lambda msg, tau: best.append(int(np.argmax(free.kernel.action_scores(msg))))
    free.act(mdp.init_state, 6)
    assert len(best) == 40 and not free.last.extra["held"]
    expected = next((k for k in range(anneal + 1, 41) if len(set(best[k - hold:k])) == 1), None)
    agent = VBPAgent(mdp, lookahead=4, **schedule, hold=hold)
    agent.act(mdp.init_state, 6)
    if expected is None:
        assert agent.last.iterations == 40 and not agent.last.extra["held"]
        return
    assert expected > anneal + 1
    assert agent.last.iterations == expected and agent.last.extra["held"] and not agent.last.converged
    assert agent._previous.changes == free._previous.changes[:expected]
    assert agent.last.action == best[expected - 1]


def test_best_recent_readout_reports_the_best_value_of_the_last_iterations() -> None:
    rng = np.random.default_rng(7)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 3), n_actions=4, horizon=8)
    values = {}
    for readout in ("last", "best_recent"):
        agent = VBPAgent(mdp, lookahead=5, preset="paper", iterations=30, anneal=10, tol=0.0, readout=readout,
                         inner_iterations=5)
        agent.act(mdp.init_state, 8)
        values[readout] = agent.last.value
        assert agent.last.iterations == 30 and agent.last.extra["slice_updates"] > 0
    assert values["best_recent"] >= values["last"] - 1e-12


@pytest.mark.parametrize("cardinality", [(2, 2, 3), (2, 2, 2)], ids=["kernel-solve", "fused-solve"])
def test_best_recent_is_the_best_valued_of_the_last_ten_iterations(cardinality: tuple[int, ...]) -> None:
    """best_recent over 30 outer iterations reports the value and action of the best of the runs stopped after 21 ..
    30 iterations (readout=last; each a prefix of the 30-iteration run), the first of them on a tie."""
    rng = np.random.default_rng(7)
    mdp = random_factored_mdp(rng, cardinality=cardinality, n_actions=4, horizon=8)
    common = {"preset": "paper", "anneal": 10, "tol": 0.0, "inner_iterations": 5}
    prefixes = []
    for n in range(21, 31):
        agent = VBPAgent(mdp, lookahead=5, iterations=n, readout="last", **common)
        prefixes.append((agent.act(mdp.init_state, 8), agent.last.value))
    agent = VBPAgent(mdp, lookahead=5, iterations=30, readout="best_recent", **common)
    assert (agent.slice_solve() != agent.kernel.solve_slice) == (max(cardinality) == 2)
    action = agent.act(mdp.init_state, 8)
    best = max(range(10), key=lambda k: prefixes[k][1])
    assert action == prefixes[best][0]
    assert agent.last.value == pytest.approx(prefixes[best][1], rel=1e-12, abs=1e-12)
    assert agent.last.iterations == 30


def test_paper_preset_is_an_option_set_that_explicit_options_override() -> None:
    mdp = one_variable_mdp(np.random.default_rng(0))
    agent = build_agent("vbp", mdp, preset="paper", iterations=7)
    assert agent.config["schedule"] == "sweep" and agent.config["damping"] == 0.9
    assert agent.config["iterations"] == 7 and agent.config["preset"] == "paper"


# ------------------------------------------------------------------------------------------- the reference code
def reference_decisions(instance: str) -> list[dict[str, str]]:
    with REFERENCE.open() as f:
        return [row for row in csv.DictReader(f) if row["instance"] == instance]


def agreement(instance: str, options: dict[str, object]) -> tuple[int, int]:
    """(matches, decisions) of ``vbp`` with ``options`` on the reference's non-cost-sensitive states."""
    mdp = catalog.load(instance)
    agent = build_agent("vbp", mdp, lookahead=4, **options)
    rows = [row for row in reference_decisions(instance) if not row["note"].startswith("cost-sensitive")]
    matches = 0
    for row in rows:
        true = set(row["true_state_fluents"].split(";"))
        state = np.array([int(name in true) for name in mdp.state_names])
        matches += mdp.action_name(agent.act(state, int(row["steps_left"]))) == row["reference_action"]
    return matches, len(rows)


@pytest.mark.parametrize("options", [{}, pytest.param({"preset": "paper"}, marks=pytest.mark.slow)],
                         ids=["defaults", "paper"])
def test_reference_decisions_on_game_of_life_5(options: dict[str, object]) -> None:
    """The defaults agree in 7 of 7 decisions (measured), the paper preset in 6 of 7; the
    preset ``fast`` (the earlier defaults) agrees in 2, which is why it is no longer the default."""
    matches, total = agreement("game_of_life_inst_mdp__5", options)
    assert total == 7 and matches >= 6


@pytest.mark.parametrize("options", [{}, pytest.param({"preset": "paper"}, marks=pytest.mark.slow)],
                         ids=["defaults", "paper"])
def test_reference_decisions_on_sysadmin_1_where_costs_do_not_matter(options: dict[str, object]) -> None:
    assert agreement("sysadmin_inst_mdp__1", options) == (4, 4)


def test_step_tol_ends_an_eps_step_once_the_messages_settle() -> None:
    """step_tol at least every change ends each eps step after one update: the run is the one-update-per-step run;
    step_tol 0 keeps every step inner_iterations long."""
    rng = np.random.default_rng(2)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, horizon=6)
    base = {"anneal": 6, "iterations": 30, "tol": 0.0}
    runs = {}
    for name, extra in {"one": {"inner_iterations": 1}, "early": {"inner_iterations": 5, "step_tol": 1.0},
                        "fixed": {"inner_iterations": 5}}.items():
        agent = VBPAgent(mdp, lookahead=4, **base, **extra)
        agent.act(mdp.init_state, 6)
        runs[name] = agent._previous
    np.testing.assert_array_equal(runs["early"].nu, runs["one"].nu)
    assert runs["early"].changes == runs["one"].changes
    assert runs["fixed"].changes != runs["one"].changes
