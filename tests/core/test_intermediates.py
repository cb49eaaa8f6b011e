"""Intermediate variables in the contract: validation, save/load (format version 4), evaluation, the simulator."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from planner.mdp import INTERMEDIATES_VERSION, FactoredMDP, MDPError, Transition
from planner.simulator import Simulator
from tests.agents.intermediates import compose, or_tree_mdp
from tests.agents.mdps import random_factored_mdp


def test_save_load_roundtrip_with_intermediates(tmp_path: Path) -> None:
    mdp = or_tree_mdp(np.random.default_rng(0), stochastic_root=True)
    path = tmp_path / "m.npz"
    mdp.save(path)
    with zipfile.ZipFile(path) as zf:
        assert json.loads(zf.read("header.json"))["format_version"] == INTERMEDIATES_VERSION
    back = FactoredMDP.load(path)
    assert back.intermediate_names == mdp.intermediate_names and back.intermediate_kinds == mdp.intermediate_kinds
    for a, b in zip(back.intermediates, mdp.intermediates, strict=True):
        assert a.parents == b.parents and np.array_equal(a.table, b.table)
    second = tmp_path / "again.npz"
    back.save(second)
    assert second.read_bytes() == path.read_bytes()


def test_an_mdp_without_intermediates_saves_as_before(tmp_path: Path) -> None:
    """No new array or header key: the file of an MDP without intermediates is the one earlier code wrote."""
    mdp = random_factored_mdp(np.random.default_rng(3))
    mdp.save(tmp_path / "m.npz")
    with zipfile.ZipFile(tmp_path / "m.npz") as zf:
        header = json.loads(zf.read("header.json"))
        assert header["format_version"] == 1 and not any(k.startswith("intermediate") for k in header)
        assert not any(name.startswith("y") for name in zf.namelist())


def test_older_code_refuses_version_4(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Code that reads versions 1-3 only (as before this change) refuses a file with intermediates."""
    import planner.mdp

    path = tmp_path / "m.npz"
    or_tree_mdp(np.random.default_rng(0)).save(path)
    monkeypatch.setattr(planner.mdp, "READABLE_VERSIONS", (1, 2, 3))
    with pytest.raises(MDPError, match="format version 4 is not one of"):
        FactoredMDP.load(path)


def test_validate_checks_intermediates() -> None:
    mdp = or_tree_mdp(np.random.default_rng(0))
    first = mdp.intermediates[0]
    forward = Transition((mdp.n_states + 1, 0), first.action_class, first.table)  # y1 reading itself
    with pytest.raises(MDPError, match="intermediate y1: parents must be distinct variable indices below"):
        dataclasses.replace(mdp, intermediates=(first, forward, *mdp.intermediates[2:])).validate()
    soft = Transition(first.parents, first.action_class, np.full(first.table.shape, 0.5))
    with pytest.raises(MDPError, match="must be deterministic"):
        dataclasses.replace(mdp, intermediates=(soft, *mdp.intermediates[1:])).validate()
    dataclasses.replace(mdp, intermediates=(soft, *mdp.intermediates[1:]),
                        intermediate_kinds=("interm",) + mdp.intermediate_kinds[1:]).validate()
    with pytest.raises(MDPError, match="names and kinds"):
        dataclasses.replace(mdp, intermediate_names=mdp.intermediate_names[:-1]).validate()
    bad_parent = dataclasses.replace(mdp.transitions[0], parents=(mdp.n_states + mdp.n_intermediates,))
    with pytest.raises(MDPError, match="transition of x0: parents must be distinct variable indices"):
        dataclasses.replace(mdp, transitions=(bad_parent, *mdp.transitions[1:])).validate()


def test_evaluate_intermediates_is_the_or_tree() -> None:
    mdp = or_tree_mdp(np.random.default_rng(1), k=5)
    n = mdp.n_states
    for bits in range(2 ** 5):
        state = np.array([(bits >> i) & 1 for i in range(5)] + [0])
        ext = mdp.evaluate_intermediates(state, 0)
        for j, tr in enumerate(mdp.intermediates):
            assert ext[n + j] == int(ext[list(tr.parents)].any())
        assert ext[-1] == int(state[:5].any())


def test_simulator_equals_the_composed_mdp_and_keeps_the_state_stream() -> None:
    """Deterministic intermediates: every step equals the step of the MDP with them folded in, on the same seed."""
    rng = np.random.default_rng(2)
    mdp = or_tree_mdp(rng, k=5, horizon=6)
    whole = compose(mdp)
    for seed in range(4):
        sims = Simulator(mdp, seed), Simulator(whole, seed)
        state = sims[0].reset()
        for t in range(mdp.horizon):
            action = int(rng.integers(mdp.n_actions))
            (nxt, r), (nxt_w, r_w) = sims[0].step(state, action, t), sims[1].step(state, action, t)
            assert np.array_equal(nxt, nxt_w) and r == pytest.approx(r_w)
            state = nxt


def test_a_stochastic_intermediate_has_its_own_stream() -> None:
    """The root flips with probability 0.2 from its own uniforms: the frequency of z' = 1 from a state where the OR is
    true matches 0.8 * P(z' | root) + 0.2 * P(z' | not root) within binomial tolerance, and the state uniforms are
    those of the same seed without intermediates."""
    mdp = or_tree_mdp(np.random.default_rng(0), k=4, stochastic_root=True)
    state = np.array([1, 0, 0, 0, 0])
    pz = mdp.transitions[-1].table[0, :, 0, 1]                       # P(z' = 1 | z = 0, root)
    expected = 0.8 * pz[1] + 0.2 * pz[0]
    trials = 4000
    hits = sum(int(Simulator(mdp, seed).step(state, 0, 0)[0][-1]) for seed in range(trials))
    assert abs(hits / trials - expected) < 4 * np.sqrt(expected * (1 - expected) / trials)
    u = Simulator(mdp, 7).uniforms(3)
    assert np.array_equal(u, np.random.default_rng(np.random.SeedSequence([7, 3])).random(mdp.n_states))


def test_fingerprint_covers_the_intermediates() -> None:
    from client.results.instances import fingerprint

    mdp = or_tree_mdp(np.random.default_rng(0))
    first = mdp.intermediates[0]
    and_table = np.zeros_like(first.table)
    and_table[..., 0] = 1.0
    and_table[1, 1, :, 0], and_table[1, 1, :, 1] = 0.0, 1.0
    changed = dataclasses.replace(mdp, intermediates=(Transition(first.parents, first.action_class, and_table),
                                                      *mdp.intermediates[1:]))
    assert fingerprint(changed.validate()) != fingerprint(mdp)
