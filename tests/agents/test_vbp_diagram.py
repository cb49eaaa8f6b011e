"""VBP's sums on decision diagrams (``planner.agents.vbp_diagram``): the diagram's forward and parent sums against
brute force over every configuration, and the kernel on diagrams (every group with a small enough diagram, by
lowering ``DIAGRAM_MIN_WORK`` to 0) against the kernel that sums over configurations: the same actions, values and
messages on compiled instances, and still exact on a tree with an intermediate."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from planner.agents import vbp_kernels
from planner.agents.vbp import VBPAgent
from planner.agents.vbp_diagram import NEG, Diagram
from planner.agents.vbp_graph import VBPGraph
from planner.rddl import catalog, repository
from tests.agents.intermediates import compose, tree_mdp
from tests.agents.mdps import exponential_q, flat_model
from tests.agents.test_vbp_signatures import _run, assert_same_decisions


def _brute_lse(values: np.ndarray, mask: np.ndarray) -> float:
    """log sum exp of ``values`` where ``mask``; NEG-like when empty."""
    picked = values[mask]
    return float(np.logaddexp.reduce(picked)) if picked.size else -np.inf


@pytest.mark.parametrize("order", [(0, 1, 2, 3), (3, 2, 1, 0), (1, 3, 0, 2)])
@pytest.mark.parametrize("seed", range(2))
def test_diagram_sums_equal_the_sums_over_every_configuration(seed: int, order: tuple[int, ...]) -> None:
    rng = np.random.default_rng(seed)
    cards, G, S = (3, 2, 4, 2), 2, 5
    P = math.prod(cards)
    label = rng.integers(0, S, size=(G, P))
    label[:, :S] = np.arange(S)                                      # every signature present in each factor
    diagram = Diagram.build(label, cards, S, order)
    B = G                                                            # one batch row per factor
    lam = [rng.normal(scale=3.0, size=(B, c)) for c in cards]
    alpha = diagram.forward(lam, diagram.roots)
    digits = np.indices(cards).reshape(len(cards), -1)               # (d, P) parent values, C order
    M = sum(lam[k][:, digits[k]] for k in range(len(cards)))         # (B, P)
    logmb = rng.normal(size=(G, S))
    beta = np.full((B, G * S), NEG)
    for g in range(G):
        beta[g, g * S:(g + 1) * S] = logmb[g]
    parents = diagram.to_parents(alpha, lam, beta)
    for g in range(G):
        for s in range(S):
            assert Diagram.log(alpha[-1])[g, g * S + s] == pytest.approx(_brute_lse(M[g], label[g] == s), abs=1e-10)
        A = M[g] + logmb[g, label[g]]
        for k, c in enumerate(cards):
            for v in range(c):
                want = _brute_lse(A - lam[k][g, v], digits[k] == v)
                assert parents[k][g, v] == pytest.approx(want, abs=1e-10)


@pytest.fixture
def diagrams(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every group with all its configurations on a diagram, however small."""
    monkeypatch.setattr(vbp_kernels, "DIAGRAM_MIN_WORK", 0)
    monkeypatch.setattr(vbp_kernels, "DIAGRAM_EDGES_PER_CONFIG", np.inf)


CASES = [
    ("sysadmin_inst_mdp__1", {}),
    ("crossing_traffic_inst_mdp__1", {}),
    ("elevators_inst_mdp__1", {}),
    ("game_of_life_inst_mdp__1", {"preset": "paper", "iterations": 15}),
    ("ippc2018/red_finned_blue_eye:1", {}),
]


@pytest.mark.parametrize(("instance", "options"), CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_diagram_kernel_decides_as_the_configuration_kernel(instance: str, options: dict[str, Any],
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    if instance.startswith("ippc2018/") and not repository.available():
        pytest.skip("needs the rddlrepository extra")
    reference, ref_messages, ref_agent = _run(instance, options, 3)
    assert all(lay.diagram is None for lay in ref_agent.kernel._layouts)
    monkeypatch.setattr(vbp_kernels, "DIAGRAM_MIN_WORK", 0)
    monkeypatch.setattr(vbp_kernels, "DIAGRAM_EDGES_PER_CONFIG", np.inf)
    decided, messages, agent = _run(instance, options, 3)
    assert any(lay.diagram is not None and grp.degree > 1
               for grp, lay in zip(agent.graph.groups, agent.kernel._layouts, strict=True))
    assert_same_decisions(decided, messages, reference, ref_messages)


@pytest.mark.parametrize("coupled", [False, True])
def test_diagram_kernel_is_exact_on_a_tree_with_an_intermediate(coupled: bool, diagrams: None) -> None:
    mdp = tree_mdp(np.random.default_rng(3), coupled)
    flat, lam = flat_model(compose(mdp)), 0.4
    agent = VBPAgent(mdp, lookahead=5, lam=lam, normalize=False, tol=1e-10, iterations=400, warm_start=False,
                     damping=0.5, min_eps=0.2, anneal=0)
    assert any(lay.diagram is not None for lay in agent.kernel._layouts)
    for state in range(4):
        action = agent.act([state], 6)
        q = exponential_q(flat, 5, lam, 0.2)[flat.index([state])]
        assert q[action] == pytest.approx(q.max(), abs=1e-9)
        assert agent.last.value == pytest.approx(q[action] / lam, abs=1e-7)


def test_no_ippc_2011_group_reaches_the_diagram_threshold() -> None:
    """The IPPC 2011 instances keep the configuration sums, so their published VBP decisions stay as they were."""
    largest = 0
    for name in catalog.names():
        graph = VBPGraph(catalog.load(name), use_invariants=False)          # every configuration: the largest P
        largest = max([largest] + [grp.size * grp.n_configs * grp.degree * graph.cmax for grp in graph.groups])
    assert 0 < largest <= vbp_kernels.DIAGRAM_MIN_WORK
