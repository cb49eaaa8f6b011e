"""Compiled tables against direct evaluation of the ground expressions on full states.

For random full states and every legal action: the CPT entry equals P(true) of the ground CPF evaluated on the
whole state (so parent sets, pruning and action classes lose nothing), flipping a state fluent outside the parents
never changes the ground CPF's value, and the sum of the reward terms equals the ground reward expression.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog
from planner.rddl import expr as E
from planner.rddl.compile import compile_mdp
from planner.rddl.ground import GroundTask, ground
from planner.rddl.parse import parse

INSTANCES = ["sysadmin_inst_mdp__2", "elevators_inst_mdp__2", "game_of_life_inst_mdp__4", "navigation_inst_mdp__1",
             "recon_inst_mdp__4", "skill_teaching_inst_mdp__3", "traffic_inst_mdp__1", "crossing_traffic_inst_mdp__1"]


def _task(name: str) -> GroundTask:
    files = catalog.find(name)
    return ground(parse(files.domain_path.read_text(), files.instance_path.read_text()))


def _env(state: np.ndarray, action: np.ndarray) -> E.Env:
    return lambda f: np.asarray(state[f.index] if f.kind == "state" else int(action[f.index]))


@pytest.mark.parametrize("name", INSTANCES)
def test_tables_match_ground_expressions(name: str) -> None:
    task = _task(name)
    mdp = compile_mdp(task)
    rng = np.random.default_rng(7)
    for _ in range(6):
        state = rng.integers(0, 2, mdp.n_states)
        for k in range(mdp.n_actions):
            env = _env(state, mdp.actions[k])
            direct = np.array([float(E.probability_true(cpf, env)) for cpf in task.cpfs])
            tabled = np.array([dist[1] for dist in mdp.next_distributions(state, k)])
            np.testing.assert_allclose(tabled, direct, rtol=0, atol=1e-12)
            assert mdp.reward(state, k) == pytest.approx(float(E.evaluate(task.reward, env)), abs=1e-9)


@pytest.mark.parametrize("name", INSTANCES)
def test_flipping_a_non_parent_never_changes_a_transition(name: str) -> None:
    task = _task(name)
    mdp = compile_mdp(task)
    rng = np.random.default_rng(11)
    for i, (cpf, tr) in enumerate(zip(task.cpfs, mdp.transitions, strict=True)):
        outside = np.setdiff1d(np.arange(mdp.n_states), tr.parents)
        if outside.size == 0:
            continue
        for _ in range(4):
            state = rng.integers(0, 2, mdp.n_states)
            action = mdp.actions[int(rng.integers(mdp.n_actions))]
            flipped = state.copy()
            flip = rng.choice(outside, size=min(3, outside.size), replace=False)
            flipped[flip] ^= 1
            before = float(E.probability_true(cpf, _env(state, action)))
            after = float(E.probability_true(cpf, _env(flipped, action)))
            assert before == after, f"{mdp.state_names[i]} changes when {mdp.state_names[flip[0]]} flips"
