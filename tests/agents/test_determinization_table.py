"""The determinization's transposition table against brute-force backward induction and the breadth-first search,
and the table as a pure cache: its capacity, its history and its fallback never change a value or a decision."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.agents.determinization import Determinization
from planner.agents.determinization_table import DeterminizedTable
from planner.agents.thts import THTSAgent
from planner.rddl import catalog
from planner.simulator import Simulator
from tests.agents.mdps import build_mdp, expected_q, flat_model, random_factored_mdp


def _likeliest_model(mdp):
    """The flat model of the most-likely-outcome determinization of ``mdp`` (ties to the lowest value)."""
    model = flat_model(mdp)
    likeliest = np.zeros(model.P.shape)
    for a, s in itertools.product(range(mdp.n_actions), range(len(model.states))):
        nxt = mdp.next_distributions(model.states[s], a).argmax(axis=1)
        likeliest[a, s, model.index(nxt)] = 1.0
    return model, type(model)(likeliest, model.R, model.states)


@pytest.mark.parametrize("seed", range(4))
def test_values_are_the_brute_force_determinized_values_at_every_depth(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=3, max_parents=2, horizon=8)
    model, determinized = _likeliest_model(mdp)
    det = Determinization(mdp)
    table = DeterminizedTable(det, mdp.horizon, 10_000)
    states = model.states.astype(det.dtype)
    for depth in range(1, mdp.horizon + 1):
        result = table.search(states, depth)
        assert result is not None
        np.testing.assert_allclose(result.q, expected_q(determinized, depth), atol=1e-12)
        breadth = det.search(states, depth)
        np.testing.assert_array_equal(result.q, breadth.q)                      # bit for bit
        np.testing.assert_array_equal(result.one_reward, breadth.reward_min == breadth.reward_max)
        np.testing.assert_array_equal(result.expansion.rows, breadth.expansion.rows)


def test_one_reward_flag_tells_single_reward_trees_apart() -> None:
    """A reward of 1 on one value of one variable only: some determinized trees earn one reward and others not, so
    the flag's comparison with the breadth-first search can fail."""
    rng = np.random.default_rng(4)
    cards, n_actions = [2, 2, 2], 2
    parents = [(0, 1), (1, 2), (2,)]
    tables = [np.eye(2)[rng.integers(2, size=tuple(cards[p] for p in par) + (n_actions,))] for par in parents]
    mdp = build_mdp("one_reward", cards, parents, tables, [((0,), np.array([[0.0, 0.0], [1.0, 1.0]]))],
                    n_actions, [0, 0, 0], 6)
    det = Determinization(mdp)
    table = DeterminizedTable(det, mdp.horizon, 1000)
    states = flat_model(mdp).states.astype(det.dtype)
    flags = []
    for depth in range(1, mdp.horizon + 1):
        breadth = det.search(states, depth)
        result = table.search(states, depth)
        assert result is not None
        np.testing.assert_array_equal(result.one_reward, breadth.reward_min == breadth.reward_max)
        flags.append(result.one_reward)
    assert np.concatenate(flags).any() and not np.concatenate(flags).all()


def test_capacity_and_history_never_change_a_value() -> None:
    rng = np.random.default_rng(7)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 3), n_actions=3, max_parents=2, horizon=7)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)
    large = DeterminizedTable(det, mdp.horizon, 100_000)
    reference = large.search(states, mdp.horizon)
    assert reference is not None
    closure = max(len(_fresh_closure(det, mdp.horizon, s)) for s in states)
    small = DeterminizedTable(det, mdp.horizon, closure)                  # room for the largest closure alone
    order = rng.permutation(len(states))
    clears = 0
    for j in order:                                                       # one root at a time, in a random order
        before = len(small)
        result = small.search(states[j:j + 1], mdp.horizon)
        assert result is not None
        clears += len(small) < before
        np.testing.assert_array_equal(result.q[0], reference.q[j])
        np.testing.assert_array_equal(result.one_reward[0], reference.one_reward[j])
    assert len(large) > closure and clears > 0                            # the small table was emptied on the way
    for depth in (1, 3, mdp.horizon):                                     # shallower queries read the same rows
        again = large.search(states, depth)
        assert again is not None
        np.testing.assert_array_equal(again.q, det.search(states, depth).q)


def _fresh_closure(det: Determinization, depth: int, state: np.ndarray) -> DeterminizedTable:
    table = DeterminizedTable(det, depth, 100_000)
    assert table.indices(state[None]) is not None
    return table


def test_a_closure_over_the_capacity_is_refused_and_remembered() -> None:
    rng = np.random.default_rng(2)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 2, 2), n_actions=3, max_parents=2, horizon=6)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)
    sizes = [len(_fresh_closure(det, 6, s)) for s in states]
    big = int(np.argmax(sizes))
    assert sizes[big] > 1
    table = DeterminizedTable(det, 6, sizes[big] - 1)
    assert table.search(states[big:big + 1], 4) is None
    assert states[big].tobytes() in table.too_large
    assert len(table) == 0


def test_thts_initializes_nodes_with_the_full_depth_determinized_value() -> None:
    """With the table, a new node with k steps left starts at the exact k-step determinized Q (no k/d scaling),
    and a decision is the same with a table that has to be emptied and with a heuristic cache that is cleared."""
    rng = np.random.default_rng(9)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    model, determinized = _likeliest_model(mdp)
    agent = THTSAgent(mdp, trials=1, seconds=0, det_table=10_000, lock_detection=False)
    assert agent.table is not None and agent.depth == mdp.horizon
    for steps in range(2, mdp.horizon + 1):
        for state in model.states:
            node = agent._make_nodes(np.asarray(state, dtype=agent.dtype)[None], steps)[0]
            q_all = np.asarray(node.q)[node.info.rep_index] - node.info.rewards[node.info.rep_of] + node.info.rewards
            np.testing.assert_allclose(q_all, expected_q(determinized, steps)[model.index(state)], atol=1e-12)
    actions = []
    for capacity in (10_000, max(len(_fresh_closure(agent.det, mdp.horizon, s)) for s in model.states)):
        agent = THTSAgent(mdp, trials=200, seconds=0, det_table=capacity, seed=3)
        played = []
        for e in range(2):
            agent.reset(e)
            sim = Simulator(mdp, e)
            state = sim.reset()
            for t in range(mdp.horizon):
                played.append(agent.act(state, mdp.horizon - t))
                state, _ = sim.step(state, played[-1], t)
        actions.append(played)
    assert actions[0] == actions[1]


@pytest.mark.parametrize("name", ["recon_inst_mdp__1", "sysadmin_inst_mdp__1"])
def test_values_equal_the_breadth_first_search_on_ippc_states(name: str) -> None:
    mdp = catalog.load(name)
    det = Determinization(mdp)
    sim, rng = Simulator(mdp, 0), np.random.default_rng(0)
    state, states = sim.reset(), []
    for t in range(12):                                   # a random trajectory: states met in play, not only s_0
        states.append(state.astype(det.dtype))
        state, _ = sim.step(state, int(rng.integers(mdp.n_actions)), t)
    table = DeterminizedTable(det, mdp.horizon, 1_000_000)
    for depth in (2, 4, 7):
        for root in states:
            breadth = det.search(root[None], depth)
            result = table.search(root[None], depth)
            assert result is not None and breadth.depth == depth
            np.testing.assert_array_equal(result.q, breadth.q)
            np.testing.assert_array_equal(result.one_reward, breadth.reward_min == breadth.reward_max)


def test_work_depth_reads_the_breadth_first_search_values_from_the_table() -> None:
    """``det_depth=work``: every new node starts at the value the agent without a table gives it (the scaled
    ``heuristic_work``-depth search), and a seeded episode with a trial budget plays the same actions."""
    rng = np.random.default_rng(12)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=3, max_parents=2, horizon=9)
    plain = THTSAgent(mdp, trials=150, seconds=0, heuristic_work=8000, seed=5)
    tabled = THTSAgent(mdp, trials=150, seconds=0, heuristic_work=8000, seed=5, det_table=10_000, det_depth="work")
    assert tabled.table is not None and 1 < plain.depth == tabled.depth < mdp.horizon
    states = flat_model(mdp).states.astype(plain.dtype)
    for steps in (2, plain.depth, mdp.horizon):
        for a, b in zip(plain._make_nodes(states, steps), tabled._make_nodes(states, steps), strict=True):
            assert a.q == b.q and a.solved == b.solved
    for agent in (plain, tabled):
        agent.reset(0)
    sim_a, sim_b = Simulator(mdp, 0), Simulator(mdp, 0)
    s_a, s_b = sim_a.reset(), sim_b.reset()
    for t in range(mdp.horizon):
        a, b = plain.act(s_a, mdp.horizon - t), tabled.act(s_b, mdp.horizon - t)
        assert a == b
        s_a, _ = sim_a.step(s_a, a, t)
        s_b, _ = sim_b.step(s_b, b, t)
