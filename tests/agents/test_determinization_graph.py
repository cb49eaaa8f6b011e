"""The determinization's successor graph as a pure cache of ``Determinization.search``: bit for bit the same answers
whatever it holds (fresh, warm from other searches, emptied at its capacity), also where the work cap stops a
search and on an MDP with intermediates."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.agents import determinization
from planner.agents.determinization import Determinization, SearchResult
from planner.agents.determinization_graph import DeterminizedGraph
from tests.agents.intermediates import or_tree_mdp
from tests.agents.mdps import flat_model, random_factored_mdp


def _assert_same(a: SearchResult, b: SearchResult) -> None:
    assert a.depth == b.depth
    for x, y in ((a.q, b.q), (a.reward_min, b.reward_min), (a.reward_max, b.reward_max),
                 (a.expansion.rewards, b.expansion.rewards), (a.expansion.rows, b.expansion.rows),
                 (a.expansion.fixed, b.expansion.fixed)):
        assert x.shape == y.shape and np.array_equal(x, y)


@pytest.mark.parametrize("seed", range(4))
def test_searches_equal_the_breadth_first_search_whatever_the_graph_holds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2), n_actions=3, max_parents=2, horizon=8)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)
    warm, tiny = DeterminizedGraph(det, 10_000), DeterminizedGraph(det, 5)
    for _ in range(30):
        batch = states[rng.integers(len(states), size=int(rng.integers(1, 5)))]    # duplicates too
        depth = int(rng.integers(1, mdp.horizon + 1))
        expected = det.search(batch, depth)
        for graph in (warm, tiny, DeterminizedGraph(det, 10_000)):
            _assert_same(expected, graph.search(batch, depth))
        assert len(tiny) <= 5 + len(states)          # emptied before a search once above its capacity
    assert 0 < len(warm) <= len(states)


def test_the_work_cap_stops_the_graph_search_at_the_same_depth(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(9)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2, 2), n_actions=4, max_parents=2, horizon=10)
    det = Determinization(mdp)
    states = flat_model(mdp).states.astype(det.dtype)[:6]
    cap = 6 * det.work_per_state + 3 * determinization.LAYER_WORK
    monkeypatch.setattr(determinization, "SEARCH_WORK_CAP", cap)
    monkeypatch.setattr("planner.agents.determinization_graph.SEARCH_WORK_CAP", cap)
    expected = det.search(states, 10)
    assert 1 < expected.depth < 10
    graph = DeterminizedGraph(det, 10_000)
    graph.search(states[:2], 10)                      # warm
    _assert_same(expected, graph.search(states, 10))


@pytest.mark.parametrize("seed", [0, 1])
def test_searches_equal_the_breadth_first_search_with_intermediates(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = or_tree_mdp(rng, k=5, horizon=5)
    det = Determinization(mdp)
    states = np.array(list(itertools.product(*[range(int(c)) for c in mdp.cardinality])), dtype=det.dtype)
    graph = DeterminizedGraph(det, 10_000)
    for _ in range(20):
        batch = states[rng.integers(len(states), size=int(rng.integers(1, 4)))]
        depth = int(rng.integers(1, mdp.horizon + 1))
        _assert_same(det.search(batch, depth), graph.search(batch, depth))
