"""THTS against exact backward induction, its determinization heuristic and reward locks against brute force."""

from __future__ import annotations

import gc
import itertools
import time

import numpy as np
import pytest

import planner.agents.determinization as determinization
import planner.agents.thts as thts_module
from planner.agents import AgentError, build_agent
from planner.agents.determinization import Determinization
from planner.agents.marginals import ForwardModel
from planner.agents.reward_lock import RewardLockDetector
from planner.agents.sogbofa import SogbofaAgent
from planner.agents.thts import THTSAgent
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator, run_episode
from tests.agents.mdps import (
    build_mdp,
    expected_q,
    flat_model,
    independent_mdp,
    one_variable_mdp,
    random_factored_mdp,
    random_rollout_q,
)


def _root_q(agent: THTSAgent, state: np.ndarray, steps: int) -> tuple[np.ndarray, bool]:
    """Q of every flat action at the root of the last decision, and whether the root was solved."""
    root = agent._graph[steps][np.asarray(state, dtype=agent.dtype).tobytes()]
    info = root.info
    return np.asarray(root.q)[info.rep_index] - info.rewards[info.rep_of] + info.rewards, root.solved


@pytest.mark.parametrize("seed", range(4))
def test_converges_to_the_exact_optimum_as_the_budget_grows(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=5)
    model = flat_model(mdp)
    steps = mdp.horizon
    exact = expected_q(model, steps)[model.index(mdp.init_state)]
    errors = []
    for budget in (1, 30, 300, 3000):
        agent = THTSAgent(mdp, trials=budget, seconds=0, seed=seed)
        agent.reset(0)
        action = agent.act(mdp.init_state, steps)
        q, solved = _root_q(agent, mdp.init_state, steps)
        errors.append(float(np.abs(q - exact).max()))
    assert solved and errors[-1] < 1e-9
    assert exact[action] == pytest.approx(exact.max(), abs=1e-9)
    assert errors[0] > errors[-1]


def test_one_variable_mdp_every_state_and_horizon() -> None:
    rng = np.random.default_rng(11)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=6)
    model = flat_model(mdp)
    agent = THTSAgent(mdp, trials=5000, seconds=0)
    for steps in range(1, mdp.horizon + 1):
        agent.reset(0)
        for x in range(4):
            agent.act(np.array([x]), steps)
            q, solved = _root_q(agent, np.array([x]), steps)
            assert solved
            np.testing.assert_allclose(q, expected_q(model, steps)[model.index([x])], atol=1e-9)


def test_deterministic_mdp_is_solved_exactly() -> None:
    rng = np.random.default_rng(5)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 3, 2), n_actions=4, max_parents=3, horizon=6,
                              deterministic=True)
    model = flat_model(mdp)
    agent = THTSAgent(mdp, trials=20000, seconds=0)
    agent.reset(1)
    agent.act(mdp.init_state, mdp.horizon)
    q, solved = _root_q(agent, mdp.init_state, mdp.horizon)
    assert solved
    np.testing.assert_allclose(q, expected_q(model, mdp.horizon)[model.index(mdp.init_state)], atol=1e-9)


def test_seeded_episodes_replay_and_seeds_matter() -> None:
    rng = np.random.default_rng(2)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=4, max_parents=2, horizon=8)
    first = run_episode(mdp, THTSAgent(mdp, trials=40, seconds=0), 7)
    second = run_episode(mdp, THTSAgent(mdp, trials=40, seconds=0), 7)
    np.testing.assert_array_equal(first.actions, second.actions)
    np.testing.assert_array_equal(first.states, second.states)
    # the agent object is reused across episodes: its caches must not change a decision
    agent = THTSAgent(mdp, trials=40, seconds=0)
    run_episode(mdp, agent, 3)
    again = run_episode(mdp, agent, 7)
    np.testing.assert_array_equal(first.actions, again.actions)


def test_deadline_and_time_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=4, max_parents=2, horizon=20)
    agent = THTSAgent(mdp, trials=0, seconds=0)
    agent.reset(0)
    action = agent.act(mdp.init_state, 20, deadline=time.monotonic() - 1.0)
    assert 0 <= action < mdp.n_actions and agent.last.iterations == 0
    with pytest.raises(AgentError, match="no deadline"):
        agent.act(mdp.init_state, 20)
    # a clock that advances one second per reading: readings 0..5 are before the deadline, one trial after each
    ticks = itertools.count()
    monkeypatch.setattr(thts_module.time, "monotonic", lambda: float(next(ticks)))
    agent.reset(0)
    agent.act(mdp.init_state, 20, deadline=5.5)
    assert agent.last.iterations == 6
    cpu = itertools.count()
    monkeypatch.setattr(thts_module.time, "process_time", lambda: float(next(cpu)))
    timed = THTSAgent(mdp, trials=0, seconds=3.5)
    timed.reset(0)
    timed.act(mdp.init_state, 20)
    assert timed.last.iterations == 3


@pytest.mark.parametrize("schedule", ["flat", "linear"])
def test_linear_schedule_front_loads_the_same_total(monkeypatch: pytest.MonkeyPatch, schedule: str) -> None:
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=4, max_parents=2, horizon=20)
    agent = THTSAgent(mdp, trials=0, seconds=3.5, schedule=schedule)
    budgets = [agent._budget(k) for k in range(1, 21)]
    assert sum(budgets) == pytest.approx(20 * 3.5)
    if schedule == "flat":
        assert budgets == [3.5] * 20
    else:
        assert budgets == sorted(budgets) and budgets[0] == pytest.approx(3.5 / 10.5) and max(budgets) < 7.0
    # a process clock that advances one second per reading: one trial per reading below the decision's budget
    cpu = itertools.count()
    monkeypatch.setattr(thts_module.time, "process_time", lambda: float(next(cpu)))
    iterations = []
    for steps in (20, 10):
        agent.reset(0)
        agent.act(mdp.init_state, steps)
        iterations.append(agent.last.iterations)
    assert iterations == ([3, 3] if schedule == "flat" else [6, 3])     # budgets 3.5, 3.5 or 6.67, 3.33


@pytest.mark.parametrize("schedule", ["flat", "linear"])
def test_max_seconds_caps_every_decision_and_linear_keeps_the_total(monkeypatch: pytest.MonkeyPatch,
                                                                    schedule: str) -> None:
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=4, max_parents=2, horizon=20)
    agent = THTSAgent(mdp, trials=0, seconds=3.5, schedule=schedule, max_seconds=5.0)
    budgets = [agent._budget(k) for k in range(1, 21)]
    uncapped = [THTSAgent(mdp, trials=0, seconds=3.5, schedule=schedule)._budget(k) for k in range(1, 21)]
    assert max(budgets) == 5.0 if schedule == "linear" else budgets == uncapped == [3.5] * 20
    assert sum(budgets) == pytest.approx(20 * 3.5)
    weights = agent.schedule_weights()
    assert (weights is None) == (schedule == "flat")
    if weights is not None:
        np.testing.assert_allclose(budgets, 3.5 * weights)
        clipped = [k for k in range(20) if budgets[k] == 5.0]      # the largest: every one above the cap, and more
        assert clipped == list(range(clipped[0], 20)) and all(uncapped[k] <= 5.0 for k in range(clipped[0]))
        assert len(clipped) > sum(u > 5.0 for u in uncapped)
        free = list(range(clipped[0]))                              # the others scaled up by one factor
        assert np.allclose(np.array(budgets)[free] / np.array(uncapped)[free], budgets[0] / uncapped[0])
        assert budgets[0] > uncapped[0]
    # a cap below seconds: no schedule under it keeps the total, every decision gets the cap
    assert [THTSAgent(mdp, seconds=3.5, schedule=schedule, max_seconds=2.0)._budget(k) for k in (1, 20)] == [2.0, 2.0]
    # the process clock advances one second per reading: one trial per reading below the decision's budget
    cpu = itertools.count()
    monkeypatch.setattr(thts_module.time, "process_time", lambda: float(next(cpu)))
    agent.reset(0)
    agent.act(mdp.init_state, 20)
    assert agent.last.iterations == (4 if schedule == "linear" else 3)        # budgets 5 (capped from 6.67), 3.5


def test_determinization_search_is_the_determinized_backward_induction() -> None:
    rng = np.random.default_rng(8)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    model = flat_model(mdp)
    likeliest = np.zeros(model.P.shape)
    for a, s in itertools.product(range(mdp.n_actions), range(len(model.states))):
        nxt = mdp.next_distributions(model.states[s], a).argmax(axis=1)
        likeliest[a, s, model.index(nxt)] = 1.0
    det = Determinization(mdp)
    states = model.states.astype(det.dtype)
    for depth in (1, 2, 5):
        reference = expected_q(type(model)(likeliest, model.R, model.states), depth)
        np.testing.assert_allclose(det.search(states, depth).q, reference, atol=1e-12)


def test_search_work_cap_stops_deepening(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(8)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)
    full = det.search(states, 5)
    assert full.depth == 5
    # room for the roots' layer and one more: the search stops at depth 2 and is the depth-2 search
    monkeypatch.setattr(determinization, "SEARCH_WORK_CAP", 2 * len(states) * det.work_per_state
                        + 2 * determinization.LAYER_WORK)
    capped = det.search(states, 5)
    assert capped.depth == 2
    np.testing.assert_array_equal(capped.q, det.search(states, 2).q)
    with pytest.raises(ValueError, match="exceeds SEARCH_WORK_CAP"):
        det.values(states, 5)


def test_max_depth_per_root_is_the_smallest_over_the_roots() -> None:
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 2, 2, 2), n_actions=4, max_parents=2, horizon=30)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)
    work = 40 * det.work_per_state + 5 * determinization.LAYER_WORK
    alone = [det.max_depth(work, 30, root[None]) for root in states]
    assert det.max_depth(work, 30, states, per_root=True) == min(alone)
    assert len(set(alone)) > 1                                             # the roots disagree: the test can fail


def test_heuristic_depth_bounds_the_work_from_states_met_in_play() -> None:
    """From the initial state (every computer up) sysadmin_5's determinized layers stay one state wide, so a depth
    measured there alone was 20 at 100,000 work units, and one search from a state with computers down then took
    23 GB; the depth is now the deepest within the budget from each training state as well."""
    mdp = catalog.load("sysadmin_inst_mdp__5")
    agent = THTSAgent(mdp, heuristic_work=100_000)
    det = agent.det
    assert det.max_depth(100_000, 40) > agent.depth                        # the initial state alone allows more
    down = np.asarray(mdp.init_state, dtype=det.dtype).copy()
    down[::3] = 0                                                          # a third of the computers down
    assert det.max_depth(100_000, agent.depth, down[None]) == agent.depth  # within the budget from there too


def _reachable(mdp, state: np.ndarray) -> list[np.ndarray]:
    model = flat_model(mdp)
    seen, frontier = {model.index(state)}, [model.index(state)]
    while frontier:
        s = frontier.pop()
        for t in np.flatnonzero(model.P[:, s].max(axis=0) > 0):
            if int(t) not in seen:
                seen.add(int(t))
                frontier.append(int(t))
    return [model.states[s] for s in sorted(seen)]


def _absorbing_mdp(rng: np.random.Generator, deterministic: bool):
    """x0 in {0, 1, 2}: value 2 is absorbing; x1, x2 boolean, random; the reward reads x0 (and the action where x0
    is not 2), so every state with x0 = 2 is a lock and some states with x0 < 2 may be (random zeros)."""
    n_a = 3
    def table(shape: tuple[int, ...], card: int) -> np.ndarray:
        if deterministic:
            return np.eye(card)[rng.integers(card, size=shape)]
        return rng.dirichlet(np.full(card, 0.5), size=shape) * (rng.random(shape + (1,)) < 0.7)
    t0 = table((3, 2, n_a), 3)
    t0 = np.where(t0.sum(axis=-1, keepdims=True) > 0, t0, np.eye(3)[0])
    t0 = t0 / t0.sum(axis=-1, keepdims=True)
    t0[2] = np.eye(3)[2]
    t1 = table((2, 3, n_a), 2)
    t1 = np.where(t1.sum(axis=-1, keepdims=True) > 0, t1, np.eye(2)[1])
    t1 = t1 / t1.sum(axis=-1, keepdims=True)
    t2 = np.eye(2)[rng.integers(2, size=(2, 2, n_a))]
    reward = rng.normal(size=(3, n_a)) * (rng.random((3, 1)) < 0.5)
    reward[2] = -1.0
    return build_mdp("absorbing", [3, 2, 2], [(0, 1), (1, 0), (2, 1)], [t0, t1, t2], [((0,), reward)], n_a,
                     [0, 0, 0], 4)


def test_reward_locks_are_sound_and_found() -> None:
    for seed in range(40):
        rng = np.random.default_rng(seed)
        mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=4,
                                  deterministic=seed % 2 == 0) if seed < 10 else _absorbing_mdp(rng, seed % 2 == 0)
        model = flat_model(mdp)
        locks = RewardLockDetector(mdp).lock_rewards(model.states)
        for state, lock in zip(model.states, locks, strict=True):
            if state[0] == 2 and mdp.name == "absorbing":
                assert lock == -1.0
            if np.isnan(lock):
                continue
            for reached in _reachable(mdp, state):
                assert model.R[model.index(reached)] == pytest.approx(np.full(mdp.n_actions, lock))
    # the sets only over-approximate: a lock the detector cannot prove is reported as none
    dead = np.zeros((2, 2, 3, 2))
    dead[0, :, :, :] = [0.5, 0.5]
    dead[1] = [0.0, 1.0]
    dead[0, :, 2] = [0.0, 1.0]
    follow = np.zeros((2, 2, 3, 2))
    follow[:, 0] = [0.3, 0.7]
    follow[:, 1] = [0.6, 0.4]
    follow[1] = [1.0, 0.0]
    mdp = build_mdp("lock", [2, 2], [(0, 1), (0, 1)], [dead, follow],
                    [((0,), np.array([[-1.0] * 3, [-5.0] * 3]))], 3, [0, 0], 5)
    detector = RewardLockDetector(mdp)
    np.testing.assert_array_equal(detector.lock_rewards(np.array([[1, 0], [1, 1]])), [-5.0, -5.0])
    assert np.isnan(detector.lock_rewards(np.array([[0, 0]]))[0])


def test_a_detector_over_its_size_limit_finds_no_locks_and_forgets_nothing() -> None:
    """Above ``max_configurations`` the detector is off (chromatic_dice's tables): it proves no lock, and the
    agent's ``forget`` between episodes still works on it."""
    mdp = build_mdp("dead", [2], [(0,)], [np.tile([[0.0, 1.0]], (2, 3, 1))], [((0,), np.zeros((2, 3)))], 3, [1], 5)
    detector = RewardLockDetector(mdp, max_configurations=1)
    assert not detector.enabled
    detector.forget()
    assert np.all(np.isnan(detector.lock_rewards(np.array([[0], [1]]))))


def test_lock_states_are_solved_at_once() -> None:
    dead = np.zeros((2, 3, 2))
    dead[0] = [0.8, 0.2]
    dead[1] = [0.0, 1.0]
    mdp = build_mdp("dead", [2], [(0,)], [dead], [((0,), np.array([[0.0, -0.1, -0.2], [-1.0, -1.0, -1.0]]))],
                    3, [1], 10)
    agent = THTSAgent(mdp, trials=100, seconds=0)
    agent.reset(0)
    agent.act(np.array([1]), 10)
    assert agent.last.iterations == 0 and agent.last.value == pytest.approx(-10.0)


@pytest.mark.parametrize("instance", ["elevators_inst_mdp__1", "traffic_inst_mdp__1"])
def test_a_decision_leaves_no_cyclic_garbage(monkeypatch: pytest.MonkeyPatch, instance: str) -> None:
    """Reference counting alone frees what a decision made: THTS can freeze its graph out of the cyclic collector's
    passes (the competition preset: the determinization on elevators, the rollout on traffic)."""
    mdp = catalog.load(instance)
    agent = build_agent("competition", mdp, seconds=0, trials=300)
    agent.reset(0)
    monkeypatch.setattr(gc, "freeze", lambda: None)
    gc.collect()
    gc.disable()
    try:
        state = mdp.init_state
        for steps in (mdp.horizon, mdp.horizon - 1):
            state = mdp.next_distributions(state, agent.act(state, steps)).argmax(axis=1)
        assert agent.last.extra["nodes"] > 300
        assert gc.collect() == 0
    finally:
        gc.enable()


def test_a_decision_freezes_its_graph_until_the_next_episode() -> None:
    mdp = random_factored_mdp(np.random.default_rng(4), cardinality=(2, 3, 2), n_actions=3, max_parents=2,
                              horizon=6)
    agent = THTSAgent(mdp, trials=200, seconds=0)
    agent.reset(0)
    agent.act(mdp.init_state, mdp.horizon)
    root = agent._graph[mdp.horizon][np.asarray(mdp.init_state, dtype=agent.dtype).tobytes()]
    assert gc.isenabled() and gc.get_freeze_count() > agent.last.extra["nodes"]
    assert not any(o is root for o in gc.get_objects())       # in no generation: no pass scans it
    agent.reset(1)
    assert gc.get_freeze_count() == 0


def test_options_and_registry() -> None:
    mdp = one_variable_mdp(np.random.default_rng(1), n_values=3, n_actions=2)
    assert isinstance(build_agent("thts", mdp, trials=3), THTSAgent)
    with pytest.raises(AgentError, match="samples.*below the minimum"):
        build_agent("thts", mdp, samples=0)


@pytest.mark.parametrize("prior_visits", [0.0, 4.0])
def test_prior_visits_weigh_the_heuristic_in_the_monte_carlo_average(prior_visits: float) -> None:
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=5)
    options = {"seconds": 0, "samples": 1, "enumerate_outcomes": 0, "prior_visits": prior_visits,
               "lock_detection": False}
    agent = THTSAgent(mdp, trials=1, **options)
    agent.reset(0)
    agent.act(mdp.init_state, 5)
    root = agent._graph[5][np.asarray(mdp.init_state, dtype=agent.dtype).tobytes()]
    [r] = [r for r, c in enumerate(root.chances) if c is not None]
    chance = root.chances[r]
    assert chance is not None and not chance.covered and chance.draws == 1
    fresh = THTSAgent(mdp, trials=1, **options)                      # the heuristic's value, before any backup
    fresh.reset(0)
    initial = fresh._node(np.asarray(mdp.init_state, dtype=fresh.dtype), 5)
    prior = initial.q[r] - initial.info.rep_rewards[r]
    p, v = chance.probs[0], chance.children[0].value
    mc = (prior_visits * prior + v) / (prior_visits + 1)
    assert root.q[r] == pytest.approx(initial.info.rep_rewards[r] + p * v + (1 - p) * mc, abs=1e-12)


@pytest.mark.parametrize("heuristic", ["determinized", "rollout"])
def test_prior_heuristic_rollout_counts_the_prior_only_for_the_rollout(heuristic: str) -> None:
    """prior_heuristic=rollout: with the rollout heuristic the search is prior_visits' search, with the
    determinization the search without prior visits (same seed, same trials: the same root values)."""
    rng = np.random.default_rng(3)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=5)
    options = {"seconds": 0, "samples": 2, "enumerate_outcomes": 0, "heuristic": heuristic, "rollout_depth": 3}

    def root_q(**extra: object) -> list[float]:
        agent = THTSAgent(mdp, trials=40, **options, **extra)
        agent.reset(0)
        agent.act(mdp.init_state, 5)
        return list(agent._graph[5][np.asarray(mdp.init_state, dtype=agent.dtype).tobytes()].q)

    guarded = root_q(prior_visits=4.0, prior_heuristic="rollout")
    assert guarded == root_q(prior_visits=4.0 if heuristic == "rollout" else 0.0)
    assert root_q(prior_visits=4.0) != root_q(prior_visits=0.0)          # the prior does change this search


@pytest.mark.parametrize("common", [False, True])
def test_common_draws_share_the_uniforms_of_a_decision_node(common: bool) -> None:
    rng = np.random.default_rng(4)
    acting = rng.dirichlet(np.full(2, 0.7), size=(2, 3))                 # variable 0 reads the action
    blind = np.repeat(rng.dirichlet(np.full(3, 0.7), size=(3, 1)), 3, axis=1)  # variable 1 does not
    mdp = build_mdp("blind", [2, 3], [(0,), (1,)], [acting, blind], [((0,), rng.normal(size=(2, 3)))], 3, [0, 0], 6)
    agent = THTSAgent(mdp, trials=12, seconds=0, samples=6, enumerate_outcomes=0, common_draws=common, seed=1)
    agent.reset(0)
    agent.act(mdp.init_state, 6)
    root = agent._graph[6][np.asarray(mdp.init_state, dtype=agent.dtype).tobytes()]
    assert len(root.chances) == 3 and all(c is not None for c in root.chances)
    # the value of the action-blind variable in each draw, in the order drawn (every draw made a new child or
    # reused one: the pool holds all of them)
    blind_draws = [[int(c.children[j].state[1]) for j in c.pool] for c in root.chances if c is not None]
    assert all(len(d) == 6 * c.blocks for d, c in zip(blind_draws, root.chances, strict=True) if c is not None)
    shortest = min(len(d) for d in blind_draws)
    same = all(d[:shortest] == blind_draws[0][:shortest] for d in blind_draws)
    assert same == common


def test_auto_heuristic_is_the_rollout_where_the_determinization_is_shallow() -> None:
    rng = np.random.default_rng(6)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    state = np.asarray(mdp.init_state)
    deep = THTSAgent(mdp, trials=1, seconds=0, heuristic="auto", auto_depth=6, rollout_depth=3)
    shallow = THTSAgent(mdp, trials=1, seconds=0, heuristic="auto", auto_depth=2, rollout_depth=3, heuristic_work=1)
    determinized = THTSAgent(mdp, trials=1, seconds=0)
    rollout = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_depth=3)
    assert determinized.depth == 6 and not deep.rollout and deep.depth == 6
    assert shallow.rollout and shallow.depth == 3
    assert THTSAgent(mdp, trials=1, seconds=0, heuristic="auto", auto_depth=7).rollout          # 6 is below 7
    for agent, same in ((deep, determinized), (shallow, rollout)):
        agent.reset(0)
        same.reset(0)
        q = agent._node(state.astype(agent.dtype), 6).q
        assert q == pytest.approx(same._node(state.astype(same.dtype), 6).q, abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_rollout_heuristic_reads_the_first_step_from_the_tables(seed: int) -> None:
    """The batched rollout heuristic (first step read from the transition rows) equals ARollout's forward pass with
    the first action as a point distribution, for every state and action; where the product of marginals is exact
    (independent variables) it equals the brute-force value of "a, then uniformly random actions"."""
    rng = np.random.default_rng(seed)
    depth = 4
    coupled = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    independent = independent_mdp(rng, cardinality=(3, 2), n_actions=4, horizon=6)
    for mdp in (coupled, independent):
        agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_depth=depth)
        model = flat_model(mdp)
        states = np.array(list(itertools.product(*[range(c) for c in mdp.cardinality])), dtype=agent.dtype)
        q = agent._rollout_q(agent.det.expand(states), depth)                          # (S, N_a)
        forward, n_a = agent.forward, mdp.n_actions
        for state, row in zip(states, q, strict=True):
            mu = np.repeat(forward.point_marginals(state), n_a, axis=0)
            per_action = forward.rollout(mu, [np.eye(n_a)] + [forward.uniform_policy()] * (depth - 1))
            np.testing.assert_allclose(row, per_action, atol=1e-12)
        if mdp is independent:
            exact = random_rollout_q(model, depth)
            np.testing.assert_allclose(q, exact[[model.index(s) for s in states]], atol=1e-12)


def test_step_work_counts_the_entries_of_a_steps_averaged_tables() -> None:
    rng = np.random.default_rng(4)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    forward = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout").forward
    transitions, rewards, levels = forward.premixed_tables(forward.uniform_policy())
    tables = [*transitions, *rewards, *(table for level in levels for table in level)]
    assert forward.step_work() == sum(table.size for table in tables) > 0


@pytest.mark.parametrize("heuristic", ["rollout", "select"])
def test_rollout_work_caps_the_rollouts_depth(heuristic: str) -> None:
    """The rollout is as deep as rollout_work affords per new node (every flat action's steps after the first), at
    most rollout_depth; where not even two steps fit, its values are the rewards alone, scaled to the steps left,
    and so are select's greedy episodes of it."""
    rng = np.random.default_rng(5)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    per_step = mdp.n_actions * THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout").forward.step_work()
    for work, depth in ((0, 1), (per_step - 1, 1), (per_step, 2), (3 * per_step + 1, 4), (10**12, 5)):
        agent = THTSAgent(mdp, trials=1, seconds=0, heuristic=heuristic, rollout_depth=5, rollout_work=work)
        assert agent._affordable_depth(5) == depth
        if heuristic == "rollout":
            assert agent.depth == depth
    agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_depth=5, rollout_work=0)
    agent.reset(0)
    state = np.asarray(mdp.init_state, dtype=agent.dtype)
    rewards = agent.det.expand(state[None], transitions=False).rewards[0]
    node = agent._node(state, 6)
    assert node.q == pytest.approx((6 * rewards[node.info.reps]).tolist(), abs=1e-12)
    greedy = THTSAgent(mdp, trials=1, seconds=0, heuristic="select", rollout_depth=5, rollout_work=0,
                       select_episodes=2)
    myopic = [_greedy_episode(mdp, e) for e in range(2)]
    assert greedy.greedy_returns["rollout"] == pytest.approx(float(np.mean(myopic)), abs=1e-9)
    for work, planned in ((0, False), (10**12, True)):
        agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_policy="plan", rollout_work=work)
        assert (agent.planner is not None) == planned


def _greedy_episode(mdp: FactoredMDP, seed: int) -> float:
    """The return of the policy that takes the action of largest immediate reward (ties to the lowest)."""
    det = Determinization(mdp)
    sim = Simulator(mdp, seed)
    state, total = sim.reset(), 0.0
    for t in range(mdp.horizon):
        rewards = det.expand(state[None].astype(det.dtype), transitions=False).rewards[0]
        state, reward = sim.step(state, int(np.argmax(rewards)), t)
        total += reward
    return total


def test_the_default_rollout_work_never_binds_on_ippc_2011() -> None:
    """The published competition runs stay the preset's: on every IPPC 2011 instance the rollout of the preset's
    depth is within the default rollout_work."""
    default = next(option.default for option in THTSAgent.options if option.name == "rollout_work")
    depth = int(THTSAgent.presets["competition"]["rollout_depth"])
    for name in catalog.names():
        mdp = catalog.load(name)
        forward = ForwardModel(mdp)
        assert mdp.n_actions * (depth - 1) * forward.step_work() <= default, name


@pytest.mark.parametrize("seed", range(3))
def test_select_compares_the_greedy_returns_of_the_two_heuristics(seed: int) -> None:
    """heuristic=select scores each heuristic by the episodes its greedy policy plays: the rollout's are ARollout's
    own episodes (same lookahead, same simulator seeds; independent variables, so no ties), the determinization's
    at full depth on a deterministic MDP are the exact optimum's; it takes the rollout only when that scores more,
    and then its nodes are the rollout heuristic's, else the determinization's."""
    rng = np.random.default_rng(seed)
    mdp = independent_mdp(rng, cardinality=(3, 2), n_actions=4, horizon=6)
    agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="select", rollout_depth=3, select_episodes=3)
    arollout = [run_episode(mdp, build_agent("arollout", mdp, lookahead=3), e).total for e in range(3)]
    assert agent.greedy_returns["rollout"] == pytest.approx(float(np.mean(arollout)), abs=1e-9)
    assert agent.rollout == (agent.greedy_returns["rollout"] > agent.greedy_returns["determinized"])
    same = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout" if agent.rollout else "determinized",
                     rollout_depth=3)
    state = np.asarray(mdp.init_state)
    for a in (agent, same):
        a.reset(0)
    assert agent.depth == same.depth
    assert agent._node(state.astype(agent.dtype), 6).q == pytest.approx(same._node(state.astype(same.dtype), 6).q,
                                                                         abs=1e-12)
    deterministic = random_factored_mdp(rng, cardinality=(2, 2, 3), n_actions=3, max_parents=2, horizon=5,
                                        deterministic=True)
    model = flat_model(deterministic)
    chosen = THTSAgent(deterministic, trials=1, seconds=0, heuristic="select", rollout_depth=2, select_episodes=2)
    optimum = expected_q(model, 5)[model.index(deterministic.init_state)].max()
    assert chosen.depth == 5 and not chosen.rollout             # ties go to the determinization
    assert chosen.greedy_returns["determinized"] == pytest.approx(optimum, abs=1e-9)
    assert chosen.greedy_returns["rollout"] <= optimum + 1e-9


def test_select_guard_keeps_the_determinization_where_it_beats_the_baselines() -> None:
    """skill_teaching_5: the rollout's greedy policy scores more than the determinization's (depth 5), so select
    takes it; the determinization's also scores more than noop and random, so with the guard it stays. traffic_1:
    the determinization plays noop exactly, so the guard lets the rollout in. The baselines' returns are those of
    the noop agent's episodes on the same seeds."""
    skill = catalog.load("skill_teaching_inst_mdp__5")
    plain = THTSAgent(skill, trials=1, seconds=0, heuristic="select", rollout_depth=9)
    guarded = THTSAgent(skill, trials=1, seconds=0, heuristic="select", rollout_depth=9, select_guard=True)
    assert plain.rollout and not guarded.rollout and guarded.depth >= guarded.config["auto_depth"]
    returns = guarded.greedy_returns
    assert returns["rollout"] > returns["determinized"] > max(returns["noop"], returns["random"])
    noop = [run_episode(skill, build_agent("noop", skill), e).total for e in range(4)]
    assert returns["noop"] == pytest.approx(float(np.mean(noop)), abs=1e-9)
    traffic = THTSAgent(catalog.load("traffic_inst_mdp__1"), trials=1, seconds=0, heuristic="select",
                        rollout_depth=9, select_guard=True)
    assert traffic.rollout and traffic.greedy_returns["determinized"] == traffic.greedy_returns["noop"]


def test_select_takes_the_rollout_where_the_likeliest_outcome_never_pays() -> None:
    """One variable that action 1 turns on with probability 0.4 (action 0 keeps it off), reward = the variable:
    the most-likely-outcome determinization sees no reward for either action (its greedy policy, ties to the lowest
    action, scores 0), ARollout's value prefers action 1, so heuristic=select takes the rollout."""
    on = np.array([[[1.0, 0.0], [0.6, 0.4]], [[1.0, 0.0], [0.6, 0.4]]])           # (x, a, x')
    mdp = build_mdp("rare", [2], [(0,)], [on], [((0,), np.array([[0.0, 0.0], [1.0, 1.0]]))], 2, [0], 6)
    agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="select", rollout_depth=3)
    assert agent.greedy_returns["determinized"] == 0.0
    assert agent.greedy_returns["rollout"] > 0.0 and agent.rollout


@pytest.mark.parametrize("enumerate_outcomes", [0, 64])
def test_the_node_limit_caps_the_graph_and_chance_nodes_keep_only_existing_children(enumerate_outcomes: int) -> None:
    rng = np.random.default_rng(11)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    agent = THTSAgent(mdp, trials=300, seconds=0, seed=2, max_nodes=15, enumerate_outcomes=enumerate_outcomes)
    agent.reset(0)
    agent.act(mdp.init_state, 6)
    nodes = {id(node) for level in agent._graph.values() for node in level.values()}
    assert agent._nodes == len(nodes) <= 15
    chances = [c for level in agent._graph.values() for node in level.values() for c in node.chances if c]
    assert chances and all(id(child) in nodes for c in chances for child in c.children)
    assert any(not c.covered for c in chances)            # some successors were never made
    for c in chances:
        assert c.mass == pytest.approx(sum(c.probs)) and len(c.index) == len(c.children) == len(c.counts)


def _bridge_mdp(horizon: int = 6) -> FactoredMDP:
    """One binary variable x (0 at the start), 4 actions: action 0 sets x to 1, every other action to 0; at x = 1
    action 0 earns 1 and the others -1, at x = 0 every action earns 0. Under uniformly random actions x = 1 loses
    (-0.5 per step), so a rollout continued at random values staying at 0 above crossing; always action 0 earns 1
    per step after the first."""
    table = np.zeros((2, 4, 2))
    table[:, 0, 1] = 1.0
    table[:, 1:, 0] = 1.0
    reward = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, -1.0, -1.0, -1.0]])
    return build_mdp("bridge", [2], [(0,)], [table], [((0,), reward)], 4, [0], horizon)


def test_rollout_plan_is_sogbofas_marginals_shifted_by_the_nodes_depth() -> None:
    """With rollout_policy=plan the rollout's steps after the first follow the decision's plan, which is SOGBOFA's
    optimized marginals from the root (the same seed and updates): a node d steps below the root reads the plan
    from step d + 1 on, uniform past its end; every rollout value is the forward pass under that policy."""
    rng = np.random.default_rng(5)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2), n_actions=3, max_parents=2, horizon=6)
    depth = 3
    agent = THTSAgent(mdp, trials=20, seconds=0, heuristic="rollout", rollout_depth=depth,
                      rollout_policy="plan", plan_updates=7, seed=2)
    reference = SogbofaAgent(mdp, lookahead=depth, updates=7, restarts=2, seed=2)
    agent.reset(1)
    reference.reset(1)
    agent.act(mdp.init_state, mdp.horizon)
    plan = reference.marginals(np.asarray(mdp.init_state), depth)                 # (depth, N_a)
    assert agent._plan is not None
    np.testing.assert_array_equal(agent._plan, plan)
    assert not np.allclose(plan, 1.0 / mdp.n_actions)
    forward, n_a = agent.forward, mdp.n_actions
    uniform = forward.uniform_policy()
    states = np.array(list(itertools.product(*[range(c) for c in mdp.cardinality])), dtype=agent.dtype)
    for offset, later in ((0, [plan[1:2], plan[2:3]]), (1, [plan[2:3], uniform]), (2, [uniform, uniform])):
        steps = mdp.horizon - offset
        q = agent._rollout_q(agent.det.expand(states), depth, agent._policy(steps, depth))
        for state, row in zip(states, q, strict=True):
            mu = np.repeat(forward.point_marginals(state), n_a, axis=0)
            np.testing.assert_allclose(row, forward.rollout(mu, [np.eye(n_a), *later]), atol=1e-12)
    # the nodes made by this decision hold those values (scaled to their steps left)
    for steps, level in agent._graph.items():
        if steps < 2:
            continue
        key, node = next(iter(level.items()))
        state = np.frombuffer(key, dtype=agent.dtype)[None]
        q = agent._rollout_q(agent.det.expand(state), min(depth, steps), agent._policy(steps, min(depth, steps)))
        cached = agent._heuristic[(key, steps)][0]
        np.testing.assert_allclose(cached, q[0][node.info.reps], atol=1e-12)


@pytest.mark.parametrize("planned", ["plan", "rounded"])
def test_rollout_plan_sees_what_a_random_continuation_hides(planned: str) -> None:
    """On the bridge MDP the uniform rollout values staying at x = 0 above stepping onto the bridge, and a search
    of one trial keeps that choice; the plan's continuation (SOGBOFA's marginals, mostly action 0; rounded: always
    action 0) reverses it, and the planned agent's seeded episodes replay exactly and earn the optimum
    (horizon - 1)."""
    mdp = _bridge_mdp()
    choices = {}
    for policy in ("uniform", planned):
        agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_depth=mdp.horizon,
                          rollout_policy=policy)
        agent.reset(0)
        choices[policy] = agent.act(mdp.init_state, mdp.horizon)
        if policy == planned:
            assert agent._plan is not None and agent._plan[1:, 0].min() > 0.5
            if planned == "rounded":
                np.testing.assert_array_equal(agent._plan, np.eye(mdp.n_actions)[[0] * mdp.horizon])
    assert choices["uniform"] != 0 and choices[planned] == 0
    returns = []
    for _ in range(2):
        agent = THTSAgent(mdp, trials=1, seconds=0, heuristic="rollout", rollout_depth=mdp.horizon,
                          rollout_policy=planned)
        agent.reset(3)
        returns.append(float(run_episode(mdp, agent, seed=3).rewards.sum()))
    assert returns[0] == returns[1] == pytest.approx(mdp.horizon - 1)
