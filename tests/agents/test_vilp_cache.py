"""VI LP's per-process model sharing (``planner.agents.vilp_cache``): identical episodes, bounded, never mixed."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from planner.agents import vilp
from planner.agents.vilp import VILPAgent
from planner.agents.vilp_cache import SHARED, SharedModels
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator

STEPS = 6
# the solver paths: MathOpt's GLOP (the default) and pywraplp's (whose dual re-solves on game_of_life_1 start cold
# enough for the auto rule to probe the primal simplex)
SOLVERS = {"mathopt": {}, "pywraplp": {"stop_bounds": False, "best_start": False}}


@pytest.fixture(autouse=True)
def empty_cache() -> None:
    SHARED.clear()


def play(mdp: FactoredMDP, seeds: range, **options: object) -> list[tuple[int, np.ndarray, np.ndarray, float | None]]:
    """A fresh agent per seed plays ``STEPS`` steps of its episode: (action, LP values, bounds, value) per step."""
    out = []
    for seed in seeds:
        agent = VILPAgent(mdp, seed=seed, **options)
        sim = Simulator(mdp, seed)
        state = sim.reset()
        for t in range(STEPS):
            action = agent.act(state, mdp.horizon - t)
            out.append((action, agent.last_values.copy(), agent.last_bounds.copy(), agent.last.value))
            state, _ = sim.step(state, action, t)
    return out


@pytest.mark.parametrize("solver", sorted(SOLVERS))
@pytest.mark.parametrize("name", ["sysadmin_inst_mdp__1", "crossing_traffic_inst_mdp__1", "game_of_life_inst_mdp__1"])
def test_shared_models_play_the_same_episodes(name: str, solver: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Fresh agents with different seeds in one process: the same actions, LP values and bounds (bit for bit, NaN
    where pruned) with and without sharing; with pywraplp, game_of_life_1 at lookahead 4 runs the auto rule's primal
    probe, whose timing is made deterministic (every solve takes one clock tick) so that both runs settle alike."""
    ticks = itertools.count()
    monkeypatch.setattr(vilp.time, "process_time", lambda: float(next(ticks)))
    mdp = catalog.load(name)
    alone = play(mdp, range(3), lookahead=4, share_models=False, **SOLVERS[solver])
    assert len(SHARED) == 0
    shared = play(mdp, range(3), lookahead=4, **SOLVERS[solver])
    assert SHARED.hits > 0 and SHARED.misses > 0
    for (a, values, bounds, value), (b, values2, bounds2, value2) in zip(alone, shared, strict=True):
        assert a == b and value == value2
        np.testing.assert_array_equal(values, values2)
        np.testing.assert_array_equal(bounds, bounds2)


def test_game_of_life_probe_runs_in_the_shared_episodes() -> None:
    """The instance above really runs the probe with pywraplp: its agents record primal re-solves."""
    mdp = catalog.load("game_of_life_inst_mdp__1")
    agent = VILPAgent(mdp, lookahead=4, seed=0, **SOLVERS["pywraplp"])
    sim = Simulator(mdp, 0)
    state = sim.reset()
    for t in range(STEPS):
        state, _ = sim.step(state, agent.act(state, mdp.horizon - t), t)
    assert any(glop.resolve_iterations["primal"] for glop in agent._models.values())


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_agents_share_arrays_but_not_solvers(solver: str) -> None:
    mdp = catalog.load("sysadmin_inst_mdp__1")
    first = VILPAgent(mdp, lookahead=4, **SOLVERS[solver])
    second = VILPAgent(mdp, lookahead=4, prune=False, seed=3, **SOLVERS[solver])
    one, two = first.glop_model(4, False), second.glop_model(4, False)
    assert one.model is two.model
    assert (one.mathopt is not two.mathopt) if solver == "mathopt" else (one.solver is not two.solver)
    assert (one.mathopt is None) == (solver == "pywraplp")
    assert first._layouts[(False, 0)] is second._layouts[(False, 0)]


@pytest.mark.parametrize("options", [{"host_rewards": False}, {"split_tree": "fewest"}, {"lookahead": 3}])
def test_options_that_shape_the_model_never_share(options: dict[str, object]) -> None:
    mdp = catalog.load("sysadmin_inst_mdp__1")
    reference = VILPAgent(mdp, lookahead=4).glop_model(4, False).model
    other = VILPAgent(mdp, **{"lookahead": 4, **options})
    model = other.glop_model(int(other.config["lookahead"]), False).model
    assert model is not reference


def test_models_with_and_without_invariants_never_share() -> None:
    mdp = catalog.load("crossing_traffic_inst_mdp__1")
    assert mdp.invariants
    agent = VILPAgent(mdp, lookahead=4)
    assert agent.glop_model(4, True).model is not agent.glop_model(4, False).model
    assert VILPAgent(mdp, lookahead=4).glop_model(4, True).model is agent.glop_model(4, True).model


def test_different_mdps_never_share() -> None:
    """Keyed by the MDP object: two loads of one instance get their own models, and a stale entry (another object
    under the same id, as after the first one is freed) is rebuilt."""
    one, two = catalog.load("sysadmin_inst_mdp__1"), catalog.load("sysadmin_inst_mdp__1")
    assert VILPAgent(one, lookahead=4).glop_model(4, False).model is not \
        VILPAgent(two, lookahead=4).glop_model(4, False).model
    cache = SharedModels()
    cache.get(one, "k", lambda: "of one")
    (full, (_, value)), = cache._items.items()
    cache._items[(id(two), "k")] = cache._items.pop(full)          # the entry of ``one`` under the id of ``two``
    assert cache.get(two, "k", lambda: "of two") == "of two"


def test_cache_is_a_bounded_lru() -> None:
    mdp = catalog.load("sysadmin_inst_mdp__1")
    cache = SharedModels(entries=2)
    builds: list[str] = []

    def build(key: str) -> str:
        builds.append(key)
        return key

    for key in ["a", "b", "a", "c", "a", "b"]:
        assert cache.get(mdp, key, lambda key=key: build(key)) == key
        assert len(cache) <= 2
    assert builds == ["a", "b", "c", "b"]          # "a" was used most recently when "c" came in, so "b" went
    assert (cache.hits, cache.misses) == (2, 4)


def test_leaf_models_are_not_shared() -> None:
    """With a leaf the last slice's reward terms depend on the steps left: those models stay the agent's own."""
    mdp = catalog.load("sysadmin_inst_mdp__1")
    agent = VILPAgent(mdp, lookahead=4, leaf="exact")
    agent.glop_model(4, False, steps_after=5)
    assert len(SHARED) == 0
    agent.glop_model(4, False)
    assert len(SHARED) == 2                        # its layout and model


def test_cache_serves_threads() -> None:
    """Agents built in several threads (as the server's) share one cache: every look-up gets its key's object and
    the bound holds."""
    mdp = catalog.load("sysadmin_inst_mdp__1")
    cache = SharedModels(entries=2)
    wrong: list[tuple[int, int]] = []

    def look_up(worker: int) -> None:
        for i in range(300):
            key = (worker + i) % 5
            if cache.get(mdp, key, lambda key=key: key) != key:
                wrong.append((worker, key))

    threads = [threading.Thread(target=look_up, args=(w,)) for w in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert wrong == [] and len(cache) <= 2 and cache.hits + cache.misses == 6 * 300
