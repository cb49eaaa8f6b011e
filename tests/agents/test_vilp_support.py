"""VI LP's reduced LP (``planner.agents.vilp_support``): the columns it drops are zero in every feasible solution, the
reduced LP has the LP values of the whole one, and the agent's decisions are unchanged beyond LP ties."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner.agents.vilp import GlopModel, VILPAgent
from planner.agents.vilp_factors import build_layout
from planner.agents.vilp_model import build_model
from planner.agents.vilp_support import alive_columns, reduced_model, support_maps
from planner.mdp import FactoredMDP, Transition
from planner.rddl import catalog
from planner.simulator import Simulator
from tests.agents.intermediates import or_tree_mdp

TOL = 1e-7
TIE_TOL = 1e-6      # bench/decision_equivalence.py's: two actions tie when both are within it of the best LP value
# instances whose next-state distributions pin columns (navigation, crossing_traffic: the robot's cell; traffic,
# elevators, recon, skill_teaching: deterministic parts) and two that pin none (game_of_life, sysadmin)
INSTANCES = ("navigation_inst_mdp__1", "crossing_traffic_inst_mdp__1", "traffic_inst_mdp__1", "elevators_inst_mdp__1",
             "recon_inst_mdp__1", "skill_teaching_inst_mdp__1", "game_of_life_inst_mdp__1", "sysadmin_inst_mdp__1")


def episode_states(mdp: FactoredMDP, steps: int, seed: int = 0) -> list[np.ndarray]:
    """The states (n,) of an episode of uniformly random actions (simulator and policy seeded with ``seed``)."""
    rng, sim = np.random.default_rng(seed), Simulator(mdp, seed)
    states = [sim.reset()]
    for t in range(steps - 1):
        states.append(sim.step(states[-1], int(rng.integers(mdp.n_actions)), t)[0])
    return states


def check_pinned_columns(mdp: FactoredMDP, lookahead: int, states: list[np.ndarray], invariants: bool = True) -> int:
    """For each state and first action: the sum of the dropped columns is 0 at its maximum over the whole LP's
    feasible set, and the reduced LP (support of all first actions) has the whole LP's value. Returns the number of
    columns dropped in all."""
    agent = VILPAgent(mdp, lookahead=lookahead, invariants=invariants)
    layout = build_layout(mdp, invariants=invariants)
    model = build_model(mdp, layout, lookahead)
    maps = support_maps(mdp, layout)
    dropped = 0
    for state in states:
        marginals = agent.next_marginals(state)
        alive = alive_columns(maps, model, np.any(marginals > 0, axis=0))
        dropped += int(np.sum(~alive))
        whole, reduced = GlopModel(model, "dual"), GlopModel(reduced_model(model, alive), "dual")
        pinned = GlopModel(dataclasses.replace(model, objective=(~alive).astype(np.float64)), "dual")
        for a in range(mdp.n_actions):
            status, most, _ = pinned.solve(marginals[a], None)
            assert status == 0 and most <= TOL, f"{mdp.name}: dropped columns reach {most} under action {a}"
            full_status, full_value, _ = whole.solve(marginals[a], None)
            status, value, _ = reduced.solve(marginals[a], None)
            assert status == full_status == 0
            assert value == pytest.approx(full_value, abs=TOL)
    return dropped


@pytest.mark.parametrize("name", INSTANCES)
def test_dropped_columns_are_zero_in_every_feasible_solution(name: str) -> None:
    mdp = catalog.load(name)
    dropped = check_pinned_columns(mdp, 4, episode_states(mdp, 4))
    assert (dropped > 0) == (name not in ("game_of_life_inst_mdp__1", "sysadmin_inst_mdp__1"))


def test_intermediates_narrow_their_own_slice() -> None:
    """The OR tree (deterministic intermediates) with inputs that stay true once true: from the all-true state no
    first action reaches a false input, which pins the false values of every intermediate of slice 1 (a fixpoint
    through the tree) and the cells that read them; the rule stays exact there and on the all-false state."""
    tree = or_tree_mdp(np.random.default_rng(0))
    keep = np.stack([np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 1.0], [1.0, 1.0]])], axis=-1)  # (x, cls, x')
    mdp = dataclasses.replace(tree, transitions=tuple(
        Transition(tr.parents, tr.action_class, keep) for tr in tree.transitions[:-1]) + tree.transitions[-1:])
    mdp = mdp.validate()
    states = [np.ones(mdp.n_states, dtype=np.int64), np.zeros(mdp.n_states, dtype=np.int64)]
    assert check_pinned_columns(mdp, 3, states, invariants=False) > 0
    layout = build_layout(mdp, invariants=False)
    model = build_model(mdp, layout, 3)
    marginals = VILPAgent(mdp, lookahead=3).next_marginals(states[0])
    alive = alive_columns(support_maps(mdp, layout), model, np.any(marginals > 0, axis=0))
    offsets = model.value_offsets
    false_values = offsets[mdp.n_states:-1]          # value 0 of every intermediate, slice 1
    assert not alive[false_values].any() and alive[false_values + 1].all()


def lp_optimal(agent: VILPAgent, state: np.ndarray, steps_left: int, action: int) -> tuple[bool, float]:
    """Whether ``action`` is within ``TIE_TOL`` of the best whole-LP value at ``state`` (every first action solved,
    no pruning, no reduction): (optimal, its gap to the best)."""
    reference = VILPAgent(agent.mdp, **{**agent.config, "prune": False, "solve_ties": True, "reduce": False})
    values, _ = reference.lp_values(state, reference.lookahead_for(steps_left))
    best = float(np.nanmax(values))
    return bool(values[action] >= best - TIE_TOL * max(1.0, abs(best))), best - float(values[action])


def assert_same_decisions(mdp: FactoredMDP, lookahead: int, decisions: int, seed: int = 0) -> int:
    """The reducing agent plays the whole-LP agent's own episode (same seeds, same states in order): same actions,
    or an action that is optimal within ``TIE_TOL`` in the whole LP; same values. Returns the decisions reduced."""
    whole = VILPAgent(mdp, lookahead=lookahead, reduce=False)
    reducing = VILPAgent(mdp, lookahead=lookahead)
    whole.reset(seed), reducing.reset(seed)
    sim = Simulator(mdp, seed)
    state, reduced = sim.reset(), 0
    for t in range(decisions):
        steps_left = mdp.horizon - t
        action, other = whole.act(state, steps_left), reducing.act(state, steps_left)
        reduced += int(reducing.last.extra.get("reduced", False))
        if action != other:
            optimal, gap = lp_optimal(whole, state, steps_left, other)
            assert optimal, f"{mdp.name} step {t}: {other} instead of {action}, {gap} below the best LP value"
        if whole.last.value is not None:
            assert reducing.last.value == pytest.approx(whole.last.value, abs=1e-6)
        state, _ = sim.step(state, action, t)
    return reduced


@pytest.mark.parametrize("name", INSTANCES)
def test_decisions_unchanged_beyond_ties(name: str) -> None:
    mdp = catalog.load(name)
    reduced = assert_same_decisions(mdp, 5, 8)
    assert (reduced > 0) == (name not in ("game_of_life_inst_mdp__1", "sysadmin_inst_mdp__1"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["navigation_inst_mdp__10", "crossing_traffic_inst_mdp__10", "traffic_inst_mdp__10",
                                  "recon_inst_mdp__10", "skill_teaching_inst_mdp__10", "elevators_inst_mdp__10"])
def test_decisions_unchanged_beyond_ties_at_lookahead_9(name: str) -> None:
    assert assert_same_decisions(catalog.load(name), 9, 3) > 0


def test_reduced_model_is_reused_while_it_covers_the_support() -> None:
    """Two decisions on the same state solve the same reduced GLOP model (warm); a state whose support the last one
    does not cover gets a new one."""
    mdp = catalog.load("navigation_inst_mdp__1")
    agent = VILPAgent(mdp, lookahead=4)
    states = episode_states(mdp, 6)
    agent.act(states[0], 40)
    first = agent._reduced[(4, True, 0)][1]
    agent.act(states[0], 40)
    assert agent._reduced[(4, True, 0)][1] is first
    moved = next(s for s in states if not np.array_equal(s, states[0]))
    agent.act(moved, 39)
    assert agent._reduced[(4, True, 0)][1] is not first


def test_reduce_false_solves_the_whole_lp() -> None:
    mdp = catalog.load("navigation_inst_mdp__1")
    agent = VILPAgent(mdp, lookahead=4, reduce=False)
    agent.act(mdp.init_state, 40)
    assert agent.last.extra["reduced"] is False and not agent._reduced
    assert agent.last.extra["lp_columns"] == agent.lp_model(4, True).n_cols
