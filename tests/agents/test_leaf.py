"""Leaf values: the push-back of terminal terms, zero leaves at the horizon, and exact leaves that make every lookahead
planner choose as the full-horizon exact agent."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents import AgentError, build_agent
from planner.agents.exact import solver_for
from planner.agents.leaf import DeterminizedLeaf, leaf_for, push_back
from planner.mdp import FactoredMDP, RewardTerm
from tests.agents.mdps import build_mdp, expected_q, flat_model, one_variable_mdp, random_factored_mdp

PLANNERS = ("arollout", "sogbofa", "vilp", "vbp")
EVIDENCE_PLANNERS = ("mfvi", "csvi")


def _term_value(term: RewardTerm, state: np.ndarray, action: int) -> float:
    return float(term.table[tuple(int(state[p]) for p in term.parents)][term.action_class[action]])


@pytest.mark.parametrize("scope", [(0,), (1,), (0, 2), (2, 1, 0)])
def test_push_back_is_the_one_step_expectation(scope: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(scope))
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=3)
    model = flat_model(mdp)
    table = rng.normal(size=tuple(int(mdp.cardinality[v]) for v in scope) + (1,))
    term = RewardTerm(scope, np.zeros(mdp.n_actions, dtype=np.int32), table)
    pushed = push_back(mdp, term)
    terminal = np.array([_term_value(term, s, 0) for s in model.states])
    for s, state in enumerate(model.states):
        for a in range(mdp.n_actions):
            assert _term_value(pushed, state, a) == pytest.approx(model.P[a, s] @ terminal, abs=1e-12)


def test_exact_leaf_turns_a_short_window_into_the_full_horizon() -> None:
    """Q_K + E[V*_{h-K}] computed from the final reward terms equals Q*_h, for every state and first action."""
    rng = np.random.default_rng(4)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=7)
    model = flat_model(mdp)
    leaf = leaf_for("exact", mdp)
    for h, k in ((7, 1), (7, 3), (5, 2)):
        final = np.array([[sum(_term_value(t, s, a) for t in leaf.final_rewards(h - k))
                           for a in range(mdp.n_actions)] for s in model.states])
        V = np.zeros(len(model.states))
        Q = model.R + final
        for _ in range(k - 1):
            V = Q.max(axis=1)
            Q = model.R + np.einsum("ast,t->sa", model.P, V)
        np.testing.assert_allclose(Q, expected_q(model, h), atol=1e-9)


def test_a_window_that_ends_at_the_horizon_gets_a_zero_leaf() -> None:
    rng = np.random.default_rng(6)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    for name in ("exact", "determinized"):
        leaf = leaf_for(name, mdp)
        assert leaf.terminal_terms(0) == () and leaf.final_rewards(0) == ()
    for planner in PLANNERS + EVIDENCE_PLANNERS:
        plain = build_agent(planner, mdp, lookahead=4)
        leafed = build_agent(planner, mdp, lookahead=4, leaf="exact")
        for steps_left in (4, 3, 1):
            plain.reset(0)
            leafed.reset(0)
            assert plain.act(mdp.init_state, steps_left) == leafed.act(mdp.init_state, steps_left)
            assert plain.last.value == leafed.last.value


def _optimal(mdp: FactoredMDP, state: np.ndarray, steps: int) -> np.ndarray:
    q = solver_for(mdp).q_values(state, steps)
    return np.flatnonzero(q >= q.max() - 1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_exact_leaf_makes_every_planner_choose_as_the_full_horizon_exact_agent(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=8)
    model = flat_model(mdp)
    agents = {p: build_agent(p, mdp, lookahead=1, leaf="exact") for p in PLANNERS}
    differ = 0
    for state in model.states:
        for steps_left in (8, 5, 2):
            best = _optimal(mdp, state, steps_left)
            q1 = solver_for(mdp).q_values(state, 1)
            differ += int(not np.isin(np.flatnonzero(q1 >= q1.max() - 1e-9), best).all())
            for planner, agent in agents.items():
                agent.reset(0)
                assert agent.act(state, steps_left) in best, (planner, state, steps_left)
    assert differ > 0          # the leaf matters: the one-step greedy choice is not optimal somewhere


@pytest.mark.parametrize("seed", range(3))
def test_exact_leaf_makes_csvi_at_lookahead_one_choose_as_the_full_horizon_exact_agent(seed: int) -> None:
    """At lookahead 1 CSVI's posterior is q(a) ~ P(O = 1 | x_0, a), affine in R(x_0, a) + E[V*(x')] when the leaf's
    terms share the steps' scale: its argmax is the optimal action (a wrong scale or offset of the leaf breaks it)."""
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=8)
    agent = build_agent("csvi", mdp, lookahead=1, leaf="exact")
    plain = build_agent("csvi", mdp, lookahead=1)
    plain_optimal = 0
    for state in flat_model(mdp).states:
        for steps_left in (8, 5, 2):
            best = _optimal(mdp, state, steps_left)
            agent.reset(0)
            plain.reset(0)
            assert agent.act(state, steps_left) in best, (state, steps_left)
            plain_optimal += int(plain.act(state, steps_left) in best)
    assert plain_optimal < 36           # without the leaf it is not optimal everywhere


def costly_goal_mdp() -> FactoredMDP:
    """One binary variable from 0: actions 0 and 1 keep it, action 2 sets it to 1 at a cost of 0.5; 1 is absorbing
    and pays 1 per step. With two or more steps left moving is optimal; one step ahead it only costs."""
    table = np.zeros((2, 3, 2))
    table[0, :, 0] = 1.0
    table[0, 2] = [0.0, 1.0]
    table[1, :, 1] = 1.0
    reward = np.array([[0.0, 0.0, -0.5], [1.0, 1.0, 0.5]])
    return build_mdp("costly_goal", [2], [(0,)], [table], [((0,), reward)], 3, [0], 6)


@pytest.mark.parametrize("planner", EVIDENCE_PLANNERS)
def test_exact_leaf_makes_the_evidence_planners_pay_for_the_goal(planner: str) -> None:
    """Lookahead 1 on the costly goal: without a leaf MFVI and CSVI stay (the move only costs within the window);
    with the exact leaf they move whenever the full-horizon optimum does, and the return estimate follows the leaf
    (V*_{h-1} grows with the steps left)."""
    mdp = costly_goal_mdp()
    agent = build_agent(planner, mdp, lookahead=1, leaf="exact")
    plain = build_agent(planner, mdp, lookahead=1)
    estimates = []
    for steps_left in range(1, 7):
        agent.reset(0)
        plain.reset(0)
        assert agent.act([0], steps_left) in _optimal(mdp, np.array([0]), steps_left)
        assert plain.act([0], steps_left) != 2
        estimates.append(agent.last.extra["return_estimate"])
    assert np.all(np.diff(estimates[1:]) > 0)


def test_exact_leaf_with_the_lp_on_a_one_variable_mdp() -> None:
    """The VI LP is exact on one-variable MDPs, so with the exact leaf any lookahead plays optimally."""
    rng = np.random.default_rng(12)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=9)
    for lookahead in (2, 3):
        agent = build_agent("vilp", mdp, lookahead=lookahead, leaf="exact")
        for x in range(4):
            for steps_left in (9, 6):
                agent.reset(0)
                assert agent.act(np.array([x]), steps_left) in _optimal(mdp, np.array([x]), steps_left)
                assert agent.last.value == pytest.approx(solver_for(mdp).q_values(np.array([x]), steps_left).max())


def test_determinized_leaf_fits_a_deterministic_one_variable_mdp_exactly() -> None:
    """With one variable the per-variable features are one-hot states, and the determinization is the MDP, so the
    fitted leaf is V*_r on every state the training episodes visited."""
    rng = np.random.default_rng(3)
    mdp = one_variable_mdp(rng, n_values=5, n_actions=3, horizon=8, deterministic=True)
    leaf = DeterminizedLeaf(mdp)
    solver = solver_for(mdp)
    for r in (1, 3, 7):
        terms = leaf.terminal_terms(r)
        for x in leaf.training_states[:, 0]:
            value = sum(_term_value(t, np.array([x]), 0) for t in terms)
            assert value == pytest.approx(solver.value_table(r)[x], abs=1e-9)


def test_leaf_errors() -> None:
    mdp = one_variable_mdp(np.random.default_rng(1), n_values=3, n_actions=2)
    with pytest.raises(AgentError, match="leaf.*not one of"):
        build_agent("arollout", mdp, leaf="oracle")
    with pytest.raises(ValueError, match="steps_after"):
        leaf_for("exact", mdp).terminal_terms(-1)
