"""VBP on configuration signatures (``vbp_graph.signatures``, ``vbp_kernels``): the signatures of a hand-built group,
and the signature kernel against the per-configuration kernel (``MAX_SIGNATURES`` 0: every configuration its own
signature) on compiled instances: the same actions, values and messages."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from planner.agents import build_agent, vbp_kernels
from planner.agents.vbp_graph import FactorGroup, signatures
from planner.rddl import catalog
from planner.simulator import Simulator

A_ROWS = [[0.9, 0.1], [0.9, 0.1]]     # (C, card): P(x' | p, c) of one configuration in both classes
B_ROWS = [[0.2, 0.8], [0.9, 0.1]]     # sorts before A_ROWS: the labels follow first appearance, not sorted order


def group(kind: str, table: np.ndarray, reward: np.ndarray) -> FactorGroup:
    """A group of G factors on two binary parents with the given ``table`` and ``reward`` (what ``signatures``
    reads); the other fields are consistent placeholders."""
    G, P, C = reward.shape
    return FactorGroup(kind, "transition" if kind == "transition" else "all",  # type: ignore[arg-type]
                       np.arange(G), np.zeros((G, 2), dtype=np.int64), (2, 2), 2 if kind == "transition" else 0, C,
                       0, table, reward, np.ones((G, 1, C)), np.tile(np.arange(P), (G, 1)), 2)


def test_signatures_number_configurations_by_first_appearance_and_pad_with_the_first() -> None:
    table = np.array([[A_ROWS, B_ROWS, A_ROWS, B_ROWS],
                      [A_ROWS, A_ROWS, B_ROWS, A_ROWS]])                         # (G, P, C, card)
    reward = np.zeros((2, 4, 2))
    reward[1, 1] = [-1.0, 0.0]                    # factor 1: configuration 1 differs from 0 only by its reward
    reward[1, 3] = [-0.0, 0.0]                    # ... and 3 equals 0 (by value: -0.0 == 0.0)
    sig = signatures(group("transition", table, reward))
    np.testing.assert_array_equal(sig.label, [[0, 1, 0, 1], [0, 1, 2, 0]])
    np.testing.assert_array_equal(sig.first, [[0, 1, 0], [0, 1, 2]])         # factor 0 padded with configuration 0
    np.testing.assert_array_equal(sig.count, [2, 3])
    assert sig.size == 3


def test_reward_signatures_read_the_rewards_and_distinct_rows_are_their_own() -> None:
    rewards = np.array([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
                        [[0.0, 1.0], [1.0, 0.0], [2.0, 0.0]]])                   # (G, P, C)
    sig = signatures(group("action_reward", rewards, np.zeros_like(rewards)))
    np.testing.assert_array_equal(sig.label, [[0, 0, 1], [0, 1, 2]])            # factor 1: every row its own
    np.testing.assert_array_equal(sig.first, [[0, 2, 0], [0, 1, 2]])
    np.testing.assert_array_equal(sig.count, [2, 3])


def _normalized(messages: np.ndarray, floor: float = -40.0) -> np.ndarray:
    """Log messages relative to their maximum (last axis), below ``floor`` (weight e^-40) cut to it: where the value of
    an (almost) impossible value is only a floor, not a number."""
    return np.maximum(messages - messages.max(axis=-1, keepdims=True), floor)


def _run(instance: str, options: dict[str, Any], decisions: int) -> tuple[list[tuple[int, float]], list[Any], Any]:
    """The first ``decisions`` decisions of episode seed 0 at lookahead 4: (action, value) each, their messages, and
    the agent."""
    mdp = catalog.load(instance)
    agent = build_agent("vbp", mdp, lookahead=4, **options)
    agent.reset(0)
    sim = Simulator(mdp, 0)
    state = sim.reset()
    out, messages = [], []
    for t in range(decisions):
        action = agent.act(state, mdp.horizon - t)
        out.append((action, float(agent.last.value)))
        messages.append(agent._previous.copy())
        state, _ = sim.step(state, action, t)
    return out, messages, agent


def assert_same_decisions(decided: list[tuple[int, float]], messages: list[Any], reference: list[tuple[int, float]],
                          ref_messages: list[Any]) -> None:
    """Two ``_run``s decided alike: the same actions, values within 1e-9, the same iteration counts, and every message
    (``_normalized``) within 1e-8."""
    for (action, value), (ref_action, ref_value) in zip(decided, reference, strict=True):
        assert action == ref_action
        assert value == pytest.approx(ref_value, rel=1e-9, abs=1e-9)
    for msg, ref in zip(messages, ref_messages, strict=True):
        assert msg.iterations == ref.iterations
        pairs = [(msg.nu, ref.nu), (msg.F, ref.F), *zip(msg.mu, ref.mu, strict=True)]
        if ref.B is not None:
            pairs.append((msg.B, ref.B))
        for new, old in pairs:
            if old is not None and old.size:
                np.testing.assert_allclose(_normalized(new), _normalized(old), rtol=0, atol=1e-8)


# the kernel's paths for signatures that group configurations: exp(M) in the normal range (the default on these
# instances); checked sums that pass (SAFE_RANGE 0: every group with parents checks); checked sums that fail, so
# that every update is recomputed with M and a maximum per signature (CHECK_RANGE -700: no sum is above e^700)
NORMAL: dict[str, float] = {}
CHECKED = {"SAFE_RANGE": 0.0}
RECOMPUTED = {"SAFE_RANGE": 0.0, "CHECK_RANGE": -700.0}
CASES = [
    ("sysadmin_inst_mdp__1", {}, NORMAL),
    ("sysadmin_inst_mdp__1", {}, RECOMPUTED),
    ("sysadmin_inst_mdp__1", {"mode": "maxent"}, NORMAL),
    ("crossing_traffic_inst_mdp__1", {"warm_start": True}, NORMAL),
    ("crossing_traffic_inst_mdp__1", {}, CHECKED),
    ("crossing_traffic_inst_mdp__1", {"mode": "maxent"}, NORMAL),
    ("crossing_traffic_inst_mdp__1", {"mode": "maxent"}, RECOMPUTED),
    ("game_of_life_inst_mdp__1", {"preset": "paper", "iterations": 15}, NORMAL),
    ("elevators_inst_mdp__1", {}, NORMAL),
    ("elevators_inst_mdp__1", {"invariants": True}, NORMAL),
    ("elevators_inst_mdp__1", {"invariants": True}, RECOMPUTED),
]


@pytest.mark.parametrize(("instance", "options", "constants"), CASES, ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in CASES])
def test_signature_kernel_decides_as_the_per_configuration_kernel(instance: str, options: dict[str, Any],
                                                                  constants: dict[str, float],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    for name, value in constants.items():
        monkeypatch.setattr(vbp_kernels, name, value)
    recomputed: list[int] = []
    segment_lse = vbp_kernels.VBPKernel._segment_lse
    monkeypatch.setattr(vbp_kernels.VBPKernel, "_segment_lse",
                        lambda kernel, gi, M: recomputed.append(gi) or segment_lse(kernel, gi, M))
    decided, messages, agent = _run(instance, options, 3)
    assert bool(recomputed) == (constants is RECOMPUTED)
    layouts = agent.kernel._layouts
    assert any(lay.n_signatures < grp.n_configs for grp, lay in zip(agent.graph.groups, layouts, strict=True))
    monkeypatch.setattr(vbp_kernels, "MAX_SIGNATURES", 0)                      # every configuration its own
    reference, ref_messages, ref_agent = _run(instance, options, 3)
    assert all(lay.n_signatures == grp.n_configs
               for grp, lay in zip(ref_agent.graph.groups, ref_agent.kernel._layouts, strict=True))
    assert_same_decisions(decided, messages, reference, ref_messages)
