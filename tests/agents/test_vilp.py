"""VI LP: exact on one-variable MDPs, an upper bound on factored ones, invariants, failure handling, options."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.exact import solver_for
from planner.agents.vilp import GlopModel, VILPAgent
from planner.agents.vilp_factors import build_layout, decompose
from planner.agents.vilp_model import build_model
from planner.mdp import FactoredMDP, RewardTerm
from planner.rddl import catalog
from tests.agents import mdps

TOL = 1e-6


def brute_q(mdp: FactoredMDP, state: np.ndarray, steps: int) -> np.ndarray:
    model = mdps.flat_model(mdp)
    return mdps.expected_q(model, steps)[model.index(state)]


def shifted(mdp: FactoredMDP, constant: float) -> FactoredMDP:
    """The same MDP with ``constant`` added to every reward R(s, a) (through its first term)."""
    first = mdp.rewards[0]
    terms = (RewardTerm(first.parents, first.action_class, first.table + constant, first.label),) + mdp.rewards[1:]
    return dataclasses.replace(mdp, rewards=terms).validate()


# ------------------------------------------------------------------------------------- exactness and bounds
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("deterministic", [False, True])
def test_one_variable_lp_equals_backward_induction(seed: int, deterministic: bool) -> None:
    rng = np.random.default_rng(seed)
    mdp = mdps.one_variable_mdp(rng, n_values=int(rng.integers(2, 6)), n_actions=int(rng.integers(2, 5)),
                                horizon=6, deterministic=deterministic)
    agent = VILPAgent(mdp)
    for steps in range(1, 7):
        for x in range(int(mdp.cardinality[0])):
            state = np.array([x])
            values, log = agent.lp_values(state, steps)
            assert log["failed_solves"] == 0
            np.testing.assert_allclose(values, brute_q(mdp, state, steps), atol=TOL)


def test_one_variable_without_hosting_is_looser_but_still_a_bound() -> None:
    """The Lemma's separate reward factor lets it pick its own conditional policy: >= the hosted (exact) LP."""
    rng = np.random.default_rng(0)
    mdp = mdps.one_variable_mdp(rng, n_values=4, n_actions=3, horizon=5)
    exact = brute_q(mdp, mdp.init_state, 5)
    loose, _ = VILPAgent(mdp, host_rewards=False).lp_values(mdp.init_state, 5)
    assert np.all(loose >= exact - TOL)
    assert np.any(loose > exact + 1e-4)


@pytest.mark.parametrize("seed", range(6))
def test_factored_lp_upper_bounds_q_star(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = mdps.random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2 + seed % 2, horizon=5,
                                   deterministic=seed == 5)
    hosted, plain = VILPAgent(mdp), VILPAgent(mdp, host_rewards=False)
    for steps in (2, 3, 5):
        q = brute_q(mdp, mdp.init_state, steps)
        tight, _ = hosted.lp_values(mdp.init_state, steps)
        loose, _ = plain.lp_values(mdp.init_state, steps)
        assert np.all(tight >= q - TOL)
        assert np.all(loose >= tight - TOL)


def test_reactivity_mdp_upper_bound() -> None:
    mdp = mdps.reactivity_mdp()
    values, _ = VILPAgent(mdp).lp_values(mdp.init_state, mdp.horizon)
    assert np.all(values >= brute_q(mdp, mdp.init_state, mdp.horizon) - TOL)


def test_constant_reward_shift_changes_no_choice() -> None:
    rng = np.random.default_rng(3)
    mdp = mdps.random_factored_mdp(rng, cardinality=(3, 2, 2), n_actions=4, horizon=6)
    moved = shifted(mdp, 7.5)
    base, other = VILPAgent(mdp, seed=1), VILPAgent(moved, seed=1)
    state = mdp.init_state
    for steps in (1, 3, 6):
        a, b = base.lp_values(state, steps)[0], other.lp_values(state, steps)[0]
        np.testing.assert_allclose(b - a, 7.5 * steps, atol=TOL)
        assert base.act(state, steps) == other.act(state, steps)


def test_agent_acts_on_the_argmax_and_reports_it() -> None:
    rng = np.random.default_rng(5)
    mdp = mdps.random_factored_mdp(rng, n_actions=4, horizon=4)
    agent = build_agent("vilp", mdp, lookahead=3)
    action = agent.act(mdp.init_state, 10)
    q = brute_q(mdp, mdp.init_state, 3)
    assert agent.last.extra["lookahead"] == 3
    assert agent.last.value == pytest.approx(float(np.nanmax(agent.last_values)))
    assert agent.last_values[action] == pytest.approx(float(np.nanmax(agent.last_values)))
    assert agent.last.value >= q.max() - TOL
    assert agent.last.converged is True


# ------------------------------------------------------------------------------------------ dual-bound pruning
@pytest.mark.parametrize("seed", range(6))
def test_dual_bounds_bound_every_first_action(seed: int) -> None:
    """The bound of every pruned action lies above its true LP value, and the argmax is the unpruned one."""
    rng = np.random.default_rng(seed)
    mdp = mdps.random_factored_mdp(rng, n_actions=5, horizon=5)
    pruning, full = VILPAgent(mdp, lookahead=4), VILPAgent(mdp, lookahead=4, prune=False)
    for state in [mdp.init_state] + [rng.integers(0, mdp.cardinality) for _ in range(4)]:
        state = np.asarray(state)
        values, _ = full.lp_values(state, 4)
        pruned, log = pruning.lp_values(state, 4, prune=True)
        bounds = pruning.last_bounds
        assert np.all(bounds >= values - TOL)
        solved = np.isfinite(pruned)
        np.testing.assert_allclose(pruned[solved], values[solved], atol=TOL)
        assert np.nanmax(pruned) == pytest.approx(values.max(), abs=TOL)
        assert log["pruned"] == int(np.sum(~solved))
        assert np.all(bounds[~solved] < values.max())


def test_floor_stops_a_solve_only_below_its_value(instances: dict[str, FactoredMDP]) -> None:
    """A dual simplex re-solve given a floor above its LP value stops early (``BELOW_FLOOR``); given one below, it
    finishes with the same value as without a floor."""
    from planner.agents.vilp import BELOW_FLOOR

    mdp = instances["sysadmin_inst_mdp__1"]
    agent = VILPAgent(mdp, lookahead=6)
    marginals = agent.next_marginals(mdp.init_state)
    glop = GlopModel(build_model(mdp, build_layout(mdp), 6), "dual")
    glop.solve(marginals[0], None)
    status, value, _ = glop.solve(marginals[3], None)
    assert status == 0
    glop.solve(marginals[0], None)
    stopped, nothing, _ = glop.solve(marginals[3], None, floor=value + 1.0)
    assert stopped == BELOW_FLOOR and np.isnan(nothing)
    finished, again, _ = glop.solve(marginals[3], None, floor=value - 1.0)
    assert finished == 0 and again == pytest.approx(value, abs=1e-9)


def test_pruning_keeps_every_choice_on_instances(instances: dict[str, FactoredMDP]) -> None:
    """Same actions with and without pruning along a random trajectory, with fewer solves (sysadmin prunes most)."""
    for name in ("sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1", "elevators_inst_mdp__1"):
        mdp = instances[name]
        rng = np.random.default_rng(0)
        pruning, full = VILPAgent(mdp, lookahead=5), VILPAgent(mdp, lookahead=5, prune=False)
        state, solves = mdp.init_state, [0, 0]
        pruning.reset(1), full.reset(1)
        for t in range(6):
            assert pruning.act(state, 40 - t) == full.act(state, 40 - t), f"{name} step {t}"
            assert pruning.last.converged is True
            solves[0] += pruning.last.extra["solves"]
            solves[1] += full.last.extra["solves"]
            state = rng.integers(0, mdp.cardinality)
        assert solves[0] <= solves[1]
        if name == "sysadmin_inst_mdp__1":
            assert solves[0] < solves[1] / 2


# ------------------------------------------------------------------------------------------ real instances
@pytest.fixture(scope="module")
def instances() -> dict[str, FactoredMDP]:
    names = ["sysadmin_inst_mdp__1", "game_of_life_inst_mdp__1", "skill_teaching_inst_mdp__1",
             "elevators_inst_mdp__1", "crossing_traffic_inst_mdp__1"]
    return {name: catalog.load(name) for name in names}


def check_against_exact(mdp: FactoredMDP, steps: int) -> None:
    q = solver_for(mdp).q_values(mdp.init_state, steps)
    values, log = VILPAgent(mdp).lp_values(mdp.init_state, steps)
    assert log["failed_solves"] == 0 and not log["invariants_dropped"]
    assert np.all(values >= q - TOL), f"{mdp.name}: LP below Q* by {float(np.max(q - values))}"
    if mdp.invariants:
        without, _ = VILPAgent(mdp, invariants=False).lp_values(mdp.init_state, steps)
        assert np.all(values <= without + TOL)


@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "skill_teaching_inst_mdp__1", "elevators_inst_mdp__1"])
def test_instance_lp_bounds_exact_at_full_horizon(instances: dict[str, FactoredMDP], name: str) -> None:
    check_against_exact(instances[name], instances[name].horizon)


@pytest.mark.parametrize("name", ["game_of_life_inst_mdp__1", "crossing_traffic_inst_mdp__1"])
def test_instance_lp_bounds_exact_at_lookahead_9(instances: dict[str, FactoredMDP], name: str) -> None:
    check_against_exact(instances[name], 9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["game_of_life_inst_mdp__1", "crossing_traffic_inst_mdp__1"])
def test_large_instance_lp_bounds_exact_at_full_horizon(instances: dict[str, FactoredMDP], name: str) -> None:
    check_against_exact(instances[name], instances[name].horizon)


def test_invariants_prune_parent_assignments(instances: dict[str, FactoredMDP]) -> None:
    mdp = instances["crossing_traffic_inst_mdp__1"]
    with_inv = build_model(mdp, build_layout(mdp, invariants=True, compress=False), 3)
    without = build_model(mdp, build_layout(mdp, invariants=False, compress=False), 3)
    assert with_inv.n_cols < without.n_cols
    assert with_inv.n_rows == without.n_rows + len(mdp.invariants)  # one invariant row each, at slice 2


def test_state_violating_an_invariant_drops_invariants(instances: dict[str, FactoredMDP]) -> None:
    mdp = instances["elevators_inst_mdp__1"]
    group = mdp.invariants[0].members
    state = mdp.init_state.copy()
    state[list(group)] = 1
    agent = VILPAgent(mdp, lookahead=4)
    agent.act(state, 40)
    assert agent.last.extra["invariants_dropped"] is True
    assert agent.last.converged is True
    assert np.isfinite(agent.last_values[agent.last.action])


def lp_values_of(mdp: FactoredMDP, compress: bool, steps: int, cells: str = "class") -> tuple[np.ndarray, int]:
    model = build_model(mdp, build_layout(mdp, compress=compress, cells=cells), steps)
    glop = GlopModel(model)
    agent = VILPAgent(mdp)
    marginals, rewards = agent.next_marginals(mdp.init_state), agent.immediate_rewards(mdp.init_state)
    values = np.array([glop.solve(marginals[a], None)[1] for a in range(mdp.n_actions)])
    return values + rewards, model.n_cols


@pytest.mark.parametrize("name", ["crossing_traffic_inst_mdp__1", "elevators_inst_mdp__1"])
def test_context_decomposition_keeps_the_lp_value(instances: dict[str, FactoredMDP], name: str) -> None:
    mdp = instances[name]
    compressed, small = lp_values_of(mdp, True, 4)
    plain, large = lp_values_of(mdp, False, 4)
    np.testing.assert_allclose(compressed, plain, atol=TOL)
    if name.startswith("crossing"):
        assert small < large / 2


@pytest.mark.parametrize("name", ["game_of_life_inst_mdp__1", "sysadmin_inst_mdp__1", "crossing_traffic_inst_mdp__1"])
def test_cells_per_class_keep_the_lp_value_with_fewer_columns(instances: dict[str, FactoredMDP], name: str) -> None:
    """Per-class cells are an exact reformulation of the shared decomposition: same LP value of every first action, and
    on these instances (a class that ignores some parents) fewer columns."""
    mdp = instances[name]
    per_class, small = lp_values_of(mdp, True, 4, "class")
    shared, large = lp_values_of(mdp, True, 4, "shared")
    np.testing.assert_allclose(per_class, shared, atol=TOL)
    assert small < large
    layout = build_layout(mdp)
    assert any(len(np.unique(f.cell_class)) > 1 and np.any(f.context[f.cell_class == 1] < 0)
               for f in layout.interior)


def test_cells_must_be_known(instances: dict[str, FactoredMDP]) -> None:
    with pytest.raises(ValueError, match="cells must be one of"):
        build_layout(instances["sysadmin_inst_mdp__1"], cells="joint")


@pytest.mark.parametrize("name", ["elevators_inst_mdp__1", "game_of_life_inst_mdp__1"])
def test_both_split_trees_give_the_same_decision_and_value(instances: dict[str, FactoredMDP], name: str) -> None:
    """``split_tree`` changes the LP's size, never its value: the decomposition is exact either way."""
    mdp = instances[name]
    state = mdp.init_state
    agents = {tree: build_agent("vilp", mdp, lookahead=3, split_tree=tree) for tree in ("greedy", "fewest")}
    actions = {tree: agent.act(state, mdp.horizon) for tree, agent in agents.items()}
    assert actions["greedy"] == actions["fewest"]
    np.testing.assert_allclose(agents["greedy"].last_values, agents["fewest"].last_values, atol=TOL)
    sizes = {tree: sum(len(f.context) for layout in agent._layouts.values() for f in layout.interior)
             for tree, agent in agents.items()}
    assert sizes["fewest"] < sizes["greedy"]                # the option reaches the agent's own layout


def context_specific_mdp(rng: np.random.Generator) -> FactoredMDP:
    """x0 (3 values) reads x1 (3 values) and x2 only when x0 == 0; x1, x2 read themselves; rewards on x0 and x1."""
    n_actions = 3
    base = rng.dirichlet(np.ones(3), size=(3, n_actions))                    # (x0, a, x0')
    gated = rng.dirichlet(np.ones(3), size=(3, 2, n_actions))                # (x1, x2, a, x0')
    t0 = np.broadcast_to(base[:, None, None], (3, 3, 2, n_actions, 3)).copy()
    t0[0] = gated
    t1 = rng.dirichlet(np.ones(3), size=(3, n_actions))
    t2 = rng.dirichlet(np.ones(2), size=(2, n_actions))
    rewards = [((0,), rng.normal(size=(3, n_actions))), ((1,), np.repeat(rng.normal(size=(3, 1)), 3, axis=1))]
    return mdps.build_mdp("context_specific", [3, 3, 2], [(0, 1, 2), (1,), (2,)], [t0, t1, t2], rewards, n_actions,
                          [1, 2, 0], 5)


@pytest.mark.parametrize("seed", range(3))
def test_context_decomposition_on_multivalued_parents(seed: int) -> None:
    mdp = context_specific_mdp(np.random.default_rng(seed))
    layout = build_layout(mdp)
    assert any(np.any(f.context < 0) for f in layout.interior)
    compressed, _ = lp_values_of(mdp, True, 5)
    plain, _ = lp_values_of(mdp, False, 5)
    np.testing.assert_allclose(compressed, plain, atol=TOL)
    assert np.all(compressed >= brute_q(mdp, mdp.init_state, 5) - TOL)


def check_groups(grid: np.ndarray, labels: np.ndarray, cards: tuple[int, ...], context: np.ndarray,
                 reps: np.ndarray) -> None:
    """Every row in exactly one group; each group a full product of its free parents with one label."""
    covered = np.zeros(len(grid), dtype=int)
    for ctx, rep in zip(context, reps, strict=True):
        members = np.all((ctx < 0) | (grid == ctx), axis=1)
        covered += members
        assert members[rep]
        assert np.all(labels[members] == labels[rep])
        assert members.sum() == np.prod([c for c, x in zip(cards, ctx, strict=True) if x < 0])
    assert np.all(covered == 1)


@pytest.mark.parametrize("tree", ["fewest", "greedy"])
def test_decompose_returns_constant_product_groups(tree: str) -> None:
    cards = (2, 3, 2, 2)
    grid = np.indices(cards).reshape(4, -1).T
    # label depends on parent 1 only when parent 0 is 1, and on parents 2, 3 otherwise
    labels = np.where(grid[:, 0] == 1, 10 + grid[:, 1], 2 * grid[:, 2] + grid[:, 3])
    fixed_only = np.array([False, False, False, True])
    context, reps = decompose(grid, labels, fixed_only, cards, tree)
    check_groups(grid, labels, cards, context, reps)
    assert np.all(context[:, 3] >= 0)
    assert len(context) < len(grid)


def test_fewest_groups_is_optimal_and_never_worse_than_greedy() -> None:
    """The exact split tree: 4 leaves for x0 or x1 or x2 (the least any tree can do), and on random labels (and a
    game_of_life-like count threshold) never more leaves than the greedy tree, always valid groups."""
    cards3 = (2, 2, 2)
    grid3 = np.indices(cards3).reshape(3, -1).T
    context, _ = decompose(grid3, grid3.max(axis=1), np.zeros(3, dtype=bool), cards3, "fewest")
    assert len(context) == 4
    rng = np.random.default_rng(0)
    cases = []
    for _ in range(6):
        cards = tuple(int(c) for c in rng.integers(2, 4, size=int(rng.integers(2, 6))))
        grid = np.indices(cards).reshape(len(cards), -1).T
        cases.append((cards, grid, rng.integers(0, 3, size=len(grid))))
    grid8 = np.indices((2,) * 9).reshape(9, -1).T
    count = grid8[:, 1:].sum(axis=1)
    cases.append(((2,) * 9, grid8, np.where(grid8[:, 0] == 1, (count >= 2) & (count <= 3), count == 3).astype(int)))
    for cards, grid, labels in cases:
        fixed_only = np.zeros(len(cards), dtype=bool)
        exact = decompose(grid, labels, fixed_only, cards, "fewest")
        check_groups(grid, labels, cards, *exact)
        greedy = decompose(grid, labels, fixed_only, cards, "greedy")
        check_groups(grid, labels, cards, *greedy)
        assert len(exact[0]) <= len(greedy[0])


# ------------------------------------------------------------------------------------------ failure paths
def test_solver_failure_falls_back_to_immediate_reward(monkeypatch: pytest.MonkeyPatch) -> None:
    from ortools.linear_solver import pywraplp

    from planner.agents import vilp

    rng = np.random.default_rng(2)
    mdp = mdps.random_factored_mdp(rng, n_actions=4, horizon=4)
    monkeypatch.setattr(vilp.GlopModel, "solve",
                        lambda self, mu1, deadline, floor=None: (pywraplp.Solver.ABNORMAL, float("nan"), 0))
    agent = VILPAgent(mdp, lookahead=3)
    action = agent.act(mdp.init_state, 3)
    immediate = brute_q(mdp, mdp.init_state, 1)
    assert immediate[action] == pytest.approx(immediate.max())
    assert agent.last.converged is False
    assert "immediate reward" in agent.last.extra["lp_fallback"]
    assert agent.last.extra["failed_solves"] == agent.last.extra["solves"] > 0


def test_past_deadline_plays_the_best_immediate_reward_without_solving() -> None:
    rng = np.random.default_rng(4)
    mdp = mdps.random_factored_mdp(rng, n_actions=4, horizon=4)
    agent = VILPAgent(mdp, lookahead=4)
    action = agent.act(mdp.init_state, 4, deadline=0.0)
    assert agent.last.extra["solves"] == 0
    assert agent.last.extra["deadline_hit"] is True
    assert "immediate reward" in agent.last.extra["lp_fallback"]
    immediate = brute_q(mdp, mdp.init_state, 1)
    assert immediate[action] == pytest.approx(immediate.max())


def test_the_first_solve_of_a_decision_gets_the_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """GLOP's time limit of every solve, the first one included, is the decision's deadline."""
    from planner.agents import vilp

    rng = np.random.default_rng(5)
    mdp = mdps.random_factored_mdp(rng, n_actions=4, horizon=4)
    limits: list[float | None] = []
    solve = vilp.GlopModel.solve

    def recording(self: vilp.GlopModel, mu1: np.ndarray, deadline: float | None,
                  floor: float | None = None) -> tuple[int, float, int]:
        limits.append(deadline)
        return solve(self, mu1, deadline, floor)

    monkeypatch.setattr(vilp.GlopModel, "solve", recording)
    deadline = time.monotonic() + 600.0
    VILPAgent(mdp, lookahead=3, prune=False).act(mdp.init_state, 3, deadline=deadline)
    assert limits and all(limit == deadline for limit in limits)


def test_all_equivalent_first_actions_skip_the_lp(instances: dict[str, FactoredMDP]) -> None:
    """crossing_traffic without a robot: every action leads to the same distributions, a pure tie."""
    mdp = instances["crossing_traffic_inst_mdp__1"]
    robot = [i for i, name in enumerate(mdp.state_names) if name.startswith("robot-at")]
    state = mdp.init_state.copy()
    state[robot] = 0
    skipping, solving = VILPAgent(mdp, lookahead=3), VILPAgent(mdp, lookahead=3, solve_ties=True)
    skipping.act(state, 40)
    assert skipping.last.value is None and skipping.last.extra["solves"] == 0 and "skipped" in skipping.last.extra
    solving.act(state, 40)
    values, _ = skipping.lp_values(state, 3)
    assert solving.last.extra["solves"] == 1
    np.testing.assert_allclose(values, solving.last.value, atol=TOL)


# ------------------------------------------------------------------------------------------ options and errors
@pytest.mark.parametrize("options, message", [
    ({"lookahead": 0}, "lookahead: 0 is below the minimum"),
    ({"invariants": "maybe"}, "option invariants: 'maybe' is not a valid bool"),
    ({"host_rewards": 2}, "option host_rewards: 2 is not a valid bool"),
    ({"lambda": 0.3}, "unknown option"),
])
def test_bad_options_are_rejected(options: dict, message: str) -> None:
    mdp = mdps.one_variable_mdp(np.random.default_rng(0))
    with pytest.raises(AgentError, match=message):
        build_agent("vilp", mdp, **options)


def test_build_model_needs_two_decisions() -> None:
    mdp = mdps.one_variable_mdp(np.random.default_rng(0))
    with pytest.raises(ValueError, match="lookahead of at least 2"):
        build_model(mdp, build_layout(mdp), 1)


def test_auto_simplex_probes_primal_only_when_dual_resolves_are_nearly_cold(
        instances: dict[str, FactoredMDP]) -> None:
    mdp = instances["sysadmin_inst_mdp__1"]
    rows = build_model(mdp, build_layout(mdp), 3).n_rows

    def after(dual: list[int], primal: list[tuple[int, float]] | None = None) -> str:
        """The algorithm after dual re-solves of ``dual`` iterations (1 s each), then (iterations, seconds)."""
        glop = GlopModel(build_model(mdp, build_layout(mdp), 3))
        for it in dual:
            glop.resolve_iterations["dual"].append(it)
            glop.resolve_seconds["dual"].append(1.0)
            glop._choose_algorithm()
        for it, sec in primal or []:
            glop.resolve_iterations[glop.algorithm].append(it)
            glop.resolve_seconds[glop.algorithm].append(sec)
            glop._choose_algorithm()
        return glop.algorithm

    assert after([5, 5, 5]) == "dual"
    assert after([rows, rows, rows]) == "primal"
    assert after([rows, rows, rows], [(2 * rows, 0.5)] * 3) == "primal"    # more iterations, but faster
    assert after([rows, rows, rows], [(1, 2.0)] * 3) == "dual"


def test_primal_probe_keeps_the_floor_of_floored_solves(instances: dict[str, FactoredMDP]) -> None:
    """While the auto rule probes the primal simplex, a solve with a floor runs the dual simplex (it can stop at the
    floor, and is no primal sample); a solve without one is a primal sample with the same value."""
    from planner.agents.vilp import BELOW_FLOOR

    mdp = instances["sysadmin_inst_mdp__1"]
    marginals = VILPAgent(mdp, lookahead=6).next_marginals(mdp.init_state)
    dual = GlopModel(build_model(mdp, build_layout(mdp), 6), "dual")
    dual.solve(marginals[0], None)
    _, value, _ = dual.solve(marginals[3], None)
    glop = GlopModel(build_model(mdp, build_layout(mdp), 6))
    glop.solve(marginals[0], None)
    glop.decisions = 1
    glop._set_algorithm("primal")                   # as after nearly cold dual re-solves
    stopped, nothing, _ = glop.solve(marginals[3], None, floor=value + 1.0)
    assert stopped == BELOW_FLOOR and np.isnan(nothing)
    assert glop.resolve_iterations["primal"] == [] and glop.algorithm == "primal" and glop.choosing
    finished, again, _ = glop.solve(marginals[3], None)
    assert finished == 0 and again == pytest.approx(value, abs=1e-9)
    assert len(glop.resolve_iterations["primal"]) == 1


def test_auto_simplex_stops_recording_once_settled(instances: dict[str, FactoredMDP]) -> None:
    """A long-running agent keeps no growing history: after the rule settles, re-solves are not recorded."""
    mdp = instances["sysadmin_inst_mdp__1"]
    agent = VILPAgent(mdp, lookahead=4, prune=False)
    rng = np.random.default_rng(1)
    for t in range(6):
        agent.act(rng.integers(0, mdp.cardinality), 40 - t)
    glop = agent.glop_model(4, False)
    assert glop.choosing is False and glop.algorithm == "dual"
    recorded = len(glop.resolve_iterations["dual"])
    assert recorded == 3
    agent.act(mdp.init_state, 30)
    assert len(glop.resolve_iterations["dual"]) == recorded


@pytest.mark.parametrize("simplex", ["dual", "primal"])
def test_either_simplex_gives_the_same_values(instances: dict[str, FactoredMDP], simplex: str) -> None:
    mdp = instances["crossing_traffic_inst_mdp__1"]
    rng = np.random.default_rng(3)
    reference, agent = VILPAgent(mdp, prune=False), VILPAgent(mdp, prune=False, simplex=simplex)
    for _ in range(3):
        state = mdp.init_state.copy()
        state[rng.integers(mdp.n_states)] ^= 1
        np.testing.assert_allclose(agent.lp_values(state, 6)[0], reference.lp_values(state, 6)[0], atol=TOL)
