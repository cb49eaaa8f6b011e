"""FactoredMDP: validation, freezing, deterministic save/load."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from planner.mdp import FactoredMDP, Invariant, MDPError, Transition
from tests.agents.mdps import random_factored_mdp, reactivity_mdp


def test_save_load_roundtrip_preserves_everything(tmp_path: Path) -> None:
    mdp = dataclasses.replace(reactivity_mdp(), invariants=(), metadata={"source": "test"})
    path = tmp_path / "m.npz"
    mdp.save(path)
    back = FactoredMDP.load(path)
    assert back.state_names == mdp.state_names and back.action_fluents == mdp.action_fluents
    assert np.array_equal(back.actions, mdp.actions) and np.array_equal(back.cardinality, mdp.cardinality)
    for a, b in zip(back.transitions, mdp.transitions, strict=True):
        assert a.parents == b.parents
        assert np.array_equal(a.table, b.table) and np.array_equal(a.action_class, b.action_class)
    for a, b in zip(back.rewards, mdp.rewards, strict=True):
        assert a.parents == b.parents and np.array_equal(a.table, b.table)
    assert back.horizon == mdp.horizon and back.metadata == {"source": "test"}


def test_save_is_byte_deterministic(tmp_path: Path) -> None:
    digests = set()
    for k in range(2):
        mdp = random_factored_mdp(np.random.default_rng(3))
        path = tmp_path / f"m{k}.npz"
        mdp.save(path)
        digests.add(hashlib.sha256(path.read_bytes()).hexdigest())
    assert len(digests) == 1


def test_load_rejects_other_format_version(tmp_path: Path) -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    path = tmp_path / "m.npz"
    mdp.save(path)
    with zipfile.ZipFile(path) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    header = json.loads(members["header.json"])
    header["format_version"] = 999
    members["header.json"] = json.dumps(header).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    with pytest.raises(MDPError, match="format version 999"):
        FactoredMDP.load(path)


def test_load_rejects_a_file_that_is_not_an_mdp(tmp_path: Path) -> None:
    path = tmp_path / "junk.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(MDPError, match="not a FactoredMDP file"):
        FactoredMDP.load(path)


def test_arrays_are_frozen() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    with pytest.raises(ValueError):
        mdp.transitions[0].table[...] = 0.5
    with pytest.raises(ValueError):
        mdp.actions[0, 0] = True


def _with_transition(mdp: FactoredMDP, i: int, tr: Transition) -> FactoredMDP:
    transitions = list(mdp.transitions)
    transitions[i] = tr
    return dataclasses.replace(mdp, transitions=tuple(transitions))


def test_validate_names_each_problem() -> None:
    mdp = random_factored_mdp(np.random.default_rng(1))
    tr = mdp.transitions[0]
    bad_probs = np.array(tr.table) * 0.5
    with pytest.raises(MDPError, match="do not sum to 1"):
        _with_transition(mdp, 0, Transition(tr.parents, tr.action_class, bad_probs)).validate()
    with pytest.raises(MDPError, match="missing class"):
        _with_transition(mdp, 0, Transition(tr.parents, np.full(mdp.n_actions, 7), tr.table)).validate()
    with pytest.raises(MDPError, match="parents must be distinct state indices"):
        _with_transition(mdp, 0, Transition(tr.parents[:-1] + (99,), tr.action_class, tr.table)).validate()
    with pytest.raises(MDPError, match="parent axes"):  # x1 has 3 values, x0 and x2 have 2
        _with_transition(mdp, 0, Transition((1,), tr.action_class, np.full((2, tr.n_classes, 2), 0.5))).validate()
    actions = np.array(mdp.actions)
    actions[[0, 1]] = actions[[1, 0]]
    with pytest.raises(MDPError, match="row 0 of actions must be noop"):
        dataclasses.replace(mdp, actions=actions).validate()
    with pytest.raises(MDPError, match="invariant"):
        dataclasses.replace(mdp, invariants=(Invariant("exactly_one", (1,)),)).validate()  # x1 has 3 values


def test_check_state_and_action_name_the_problem() -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))  # cardinalities (2, 3, 2)
    assert mdp.check_state([1, 2, 0]).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="shape"):
        mdp.check_state([0, 1])
    with pytest.raises(ValueError, match="outside 0..1"):
        mdp.check_state([2, 0, 0])
    with pytest.raises(ValueError, match="non-integer"):
        mdp.check_state([0.5, 0, 0])
    with pytest.raises(ValueError, match="illegal action index 9"):
        mdp.check_action(9)
    with pytest.raises(ValueError, match="integer index"):
        mdp.check_action(True)
