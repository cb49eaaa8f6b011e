"""CPT and reward entries against values worked out by hand from the RDDL text.

sysadmin instance 1: CONNECTED(c1,c4), CONNECTED(c3,c4), CONNECTED(c6,c4) are the links into c4, REBOOT-PROB =
0.05, so P(running'(c4)) = 1 if reboot(c4); else .45 + .5 * (1 + k) / (1 + 3) with k of c1, c3, c6 running if
running(c4); else 0.05. Reward: running(c) - 0.75 * reboot(c) per computer.

game_of_life instance 1 (3x3 grid): NOISE-PROB(x2,y2) = 0.014217583 and the centre cell has all 8 others as
NEIGHBORs; alive' is Bernoulli(1 - noise) when (alive with 2 or 3 live neighbours) or (dead with exactly 3) or
set, else Bernoulli(noise). Reward: alive(x,y) - set(x,y) per cell.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.mdp import FactoredMDP
from planner.rddl import catalog


def _state(mdp: FactoredMDP, true: list[str]) -> np.ndarray:
    state = np.zeros(mdp.n_states, dtype=np.int64)
    for name in true:
        state[mdp.state_names.index(name)] = 1
    return state


def _action(mdp: FactoredMDP, name: str) -> int:
    names = [mdp.action_name(k) for k in range(mdp.n_actions)]
    return names.index(name)


def _p_true(mdp: FactoredMDP, state: np.ndarray, action: str, var: str) -> float:
    return float(mdp.next_distributions(state, _action(mdp, action))[mdp.state_names.index(var)][1])


@pytest.fixture(scope="module")
def sysadmin() -> FactoredMDP:
    return catalog.load("sysadmin_inst_mdp__1")


@pytest.fixture(scope="module")
def life() -> FactoredMDP:
    return catalog.load("game_of_life_inst_mdp__1")


@pytest.mark.parametrize("neighbours", [[], ["c1"], ["c1", "c3"], ["c1", "c3", "c6"], ["c6"]])
def test_sysadmin_running_probability(sysadmin: FactoredMDP, neighbours: list[str]) -> None:
    others = ["running(c2)", "running(c5)", "running(c9)"]  # not linked into c4: must not matter
    up = _state(sysadmin, ["running(c4)"] + [f"running({c})" for c in neighbours] + others)
    down = _state(sysadmin, [f"running({c})" for c in neighbours])
    k = len(neighbours)
    assert _p_true(sysadmin, up, "noop", "running(c4)") == pytest.approx(0.45 + 0.5 * (1 + k) / 4)
    assert _p_true(sysadmin, down, "noop", "running(c4)") == pytest.approx(0.05)
    assert _p_true(sysadmin, down, "reboot(c4)", "running(c4)") == 1.0
    assert _p_true(sysadmin, up, "reboot(c1)", "running(c4)") == pytest.approx(0.45 + 0.5 * (1 + k) / 4)


def test_sysadmin_parents_and_classes(sysadmin: FactoredMDP) -> None:
    tr = sysadmin.transitions[sysadmin.state_names.index("running(c4)")]
    assert tuple(sysadmin.state_names[p] for p in tr.parents) == ("running(c1)", "running(c3)", "running(c4)",
                                                                  "running(c6)")
    assert tr.n_classes == 2 and tr.action_class[0] == 0
    assert np.flatnonzero(tr.action_class == 1).tolist() == [_action(sysadmin, "reboot(c4)")]


def test_sysadmin_reward(sysadmin: FactoredMDP) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        state = rng.integers(0, 2, sysadmin.n_states)
        action = int(rng.integers(sysadmin.n_actions))
        expected = state.sum() - 0.75 * sysadmin.actions[action].sum()
        assert sysadmin.reward(state, action) == pytest.approx(expected)
    assert len(sysadmin.rewards) == 20
    assert sum(term.action_dependent for term in sysadmin.rewards) == 10


NOISE = 0.014217583
CENTRE = "alive(x2,y2)"
RING = ["alive(x1,y1)", "alive(x1,y2)", "alive(x1,y3)", "alive(x2,y1)", "alive(x2,y3)", "alive(x3,y1)",
        "alive(x3,y2)", "alive(x3,y3)"]


@pytest.mark.parametrize("alive, live_neighbours, survives", [
    (True, 1, False), (True, 2, True), (True, 3, True), (True, 4, False),
    (False, 2, False), (False, 3, True), (False, 4, False),
])
def test_game_of_life_rules_and_noise(life: FactoredMDP, alive: bool, live_neighbours: int, survives: bool) -> None:
    state = _state(life, ([CENTRE] if alive else []) + RING[:live_neighbours])
    expected = 1.0 - NOISE if survives else NOISE
    assert _p_true(life, state, "noop", CENTRE) == pytest.approx(expected)
    assert _p_true(life, state, "set(x2,y2)", CENTRE) == pytest.approx(1.0 - NOISE)
    assert _p_true(life, state, "set(x1,y1)", CENTRE) == pytest.approx(expected)


def test_game_of_life_reward_charges_one_per_set(life: FactoredMDP) -> None:
    state = _state(life, ["alive(x1,y1)", "alive(x3,y3)"])
    assert life.reward(state, 0) == pytest.approx(2.0)
    assert life.reward(state, _action(life, "set(x2,y2)")) == pytest.approx(1.0)


def test_elevators_two_elevators_have_25_legal_actions() -> None:
    # 2 elevators x 4 action fluents, at most 2 true, at most one per elevator: 1 + 8 + 4 * 4 = 25 (37 without
    # the state-action constraint: 1 + 8 + C(8, 2)).
    mdp = catalog.load("elevators_inst_mdp__2")
    assert mdp.n_actions == 25
    per_elevator = {}
    for k, name in enumerate(mdp.action_fluents):
        per_elevator.setdefault(name.split("(")[1], []).append(k)
    for cols in per_elevator.values():
        assert mdp.actions[:, cols].sum(axis=1).max() == 1
    sizes = mdp.actions.sum(axis=1)
    assert sizes.tolist() == sorted(sizes.tolist())


@pytest.fixture(scope="module")
def traffic() -> FactoredMDP:
    return catalog.load("traffic_inst_mdp__1")


# traffic: both lights equal -> the phase advances on its own (s1' = s2, s2' = ~s1); otherwise only advance(i)
# moves it. So (0,0) -> (0,1) -> [advance] (1,1) -> (1,0) -> [advance] (0,0).
@pytest.mark.parametrize("phase, advance, after", [
    ((0, 0), False, (0, 1)), ((0, 0), True, (0, 1)),
    ((0, 1), False, (0, 1)), ((0, 1), True, (1, 1)),
    ((1, 1), False, (1, 0)), ((1, 1), True, (1, 0)),
    ((1, 0), False, (1, 0)), ((1, 0), True, (0, 0)),
])
def test_traffic_light_cycle(traffic: FactoredMDP, phase: tuple[int, int], advance: bool,
                             after: tuple[int, int]) -> None:
    mdp = traffic
    lights = ["light-signal1(ia3a6)", "light-signal2(ia3a6)"]
    state = _state(mdp, [name for name, on in zip(lights, phase, strict=True) if on])
    action = "advance(ia3a6)" if advance else "noop"
    assert tuple(int(_p_true(mdp, state, action, name)) for name in lights) == after
    assert all(_p_true(mdp, state, action, name) in (0.0, 1.0) for name in lights)
