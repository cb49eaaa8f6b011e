"""State-dependent legality (issue 13): constraints that read the state become legality factors of the
``FactoredMDP``, checked against pyRDDLGym's own precondition check, saved in the ``.npz`` (format version 3 only
when present) and enforced by the simulator. Data: ``tests/data/legality`` (see its README)."""

from __future__ import annotations

import io
import itertools
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from planner.mdp import LEGALITY_VERSION, FactoredMDP, MDPError
from planner.rddl import catalog, compile_files, repository
from planner.rddl.limits import CompileLimitError
from planner.simulator import Simulator
from tests.rddl.oracle_lifted import LiftedOracle

DATA = Path(__file__).parent.parent / "data" / "legality"
GUARD = DATA / "guard_domain.rddl", DATA / "guard_instance.rddl"


@pytest.fixture(scope="module")
def guard() -> FactoredMDP:
    return compile_files(*GUARD)


def _every_state(mdp: FactoredMDP) -> np.ndarray:
    """Every state of ``mdp``: (prod cardinality, n) int."""
    return np.array(list(itertools.product(*[range(int(c)) for c in mdp.cardinality])), dtype=np.int64)


def test_legality_agrees_with_pyrddlgym_on_every_state_and_joint_action(guard: FactoredMDP) -> None:
    """Every joint action (all 2^7, not only our candidates) in every state: legal for us (a candidate that every
    factor allows there) exactly when pyRDDLGym's ``check_action_preconditions`` accepts it."""
    oracle = LiftedOracle(*GUARD, guard)
    rows = {tuple(row): k for k, row in enumerate(guard.actions.tolist())}
    states = _every_state(guard)
    masks = guard.legal_mask(states)
    legal_counts = set()
    for state, mask in zip(states, masks, strict=True):
        assert np.array_equal(mask, guard.legal_mask(state))
        for action in itertools.product((False, True), repeat=len(guard.action_fluents)):
            k = rows.get(action)
            ours = k is not None and bool(mask[k])
            assert ours == oracle.legal(state, np.array(action)), (state.tolist(), action)
        legal_counts.add(int(mask.sum()))
    assert len(legal_counts) > 3  # the legal set really depends on the state


def test_noop_is_row_0_and_illegal_at_low_power(guard: FactoredMDP) -> None:
    assert guard.action_name(0) == "noop"
    power = guard.state_names.index("power")
    states = _every_state(guard)
    masks = guard.legal_mask(states)
    low = states[:, power] == guard.value_names[power].index("@low")
    assert not masks[low, 0].any() and masks[~low, 0].all()
    for state in states[low]:
        default = guard.default_action(state)
        assert default > 0 and guard.legal_mask(state)[default]
        assert not guard.legal_mask(state)[:default].any()


def test_the_simulator_refuses_an_illegal_action_naming_it_and_the_constraint(guard: FactoredMDP) -> None:
    sim = Simulator(guard, seed=0)
    state = sim.reset()  # open(r1) only, power @mid
    fix_r2 = next(k for k in range(guard.n_actions) if guard.action_name(k) == "fix(r2)")
    assert not guard.legal_mask(state)[fix_r2]
    with pytest.raises(MDPError, match=r"illegal action fix\(r2\) in this state of guard_1: it violates .*"
                                       r"guard_domain\.rddl:\d+: forall_\{\?r : room\} \[ fix\(\?r\) => open\(\?r\) \]"
                                       r".*\(where open\(r2\)=false\)"):
        sim.step(state, fix_r2, 0)
    fix_r1 = next(k for k in range(guard.n_actions) if guard.action_name(k) == "fix(r1)")
    nxt, reward = sim.step(state, fix_r1, 0)
    assert nxt.shape == state.shape and reward == guard.reward(state, fix_r1)


def test_npz_round_trip_keeps_the_factors_and_is_version_3(guard: FactoredMDP) -> None:
    buffers = [io.BytesIO(), io.BytesIO()]
    for buf in buffers:
        guard.save(buf)
    assert buffers[0].getvalue() == buffers[1].getvalue()
    with zipfile.ZipFile(io.BytesIO(buffers[0].getvalue())) as zf:
        assert json.loads(zf.read("header.json"))["format_version"] == LEGALITY_VERSION
    loaded = FactoredMDP.load(io.BytesIO(buffers[0].getvalue()))
    assert len(loaded.legality) == len(guard.legality)
    for ours, theirs in zip(guard.legality, loaded.legality, strict=True):
        assert ours.parents == theirs.parents and ours.label == theirs.label
        assert np.array_equal(ours.action_class, theirs.action_class) and np.array_equal(ours.table, theirs.table)
        assert theirs.table.dtype == bool
    states = _every_state(guard)
    assert np.array_equal(loaded.legal_mask(states), guard.legal_mask(states))


def test_an_ippc2011_file_has_no_legality_and_keeps_its_format() -> None:
    """Without state-dependent constraints nothing is added: version 1, the same members as before."""
    mdp = catalog.load("sysadmin_inst_mdp__1")
    assert mdp.legality == ()
    buf = io.BytesIO()
    mdp.save(buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zf:
        header = json.loads(zf.read("header.json"))
        assert header["format_version"] == 1 and "legality_labels" not in header
        assert not any(name.startswith("l") and name[1].isdigit() for name in zf.namelist())
    assert mdp.legal_mask(mdp.init_state).all() and mdp.default_action(mdp.init_state) == 0


def test_validate_refuses_a_factor_of_the_wrong_shape(guard: FactoredMDP) -> None:
    from dataclasses import replace

    from planner.mdp import Legality

    factor = guard.legality[0]
    bad = Legality(factor.parents, factor.action_class, np.ones((3, factor.table.shape[-1]), dtype=bool), "x")
    with pytest.raises(MDPError, match="legality factor 0: parent axes"):
        replace(guard, legality=(bad,)).validate()


def test_the_daemon_falls_back_to_the_first_legal_action_where_noop_is_illegal(guard: FactoredMDP) -> None:
    from server.compiler import InstanceInfo

    info = InstanceInfo.of(guard)
    for state in _every_state(guard):
        assert info.default_action(state) == guard.default_action(state)
    assert info.default_action(guard.init_state) == 0


@pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not installed")
def test_a_legality_factor_too_large_is_an_error_at_its_constraint() -> None:
    """cooperative_recon 5: ``support-agent(?a1, ?a2) => exists_{?x, ?y} [agent-at(?a1, ?x, ?y) & agent-at(?a2, ?x,
    ?y)]`` reads both agents' 32 position fluents."""
    files = catalog.find("ippc2018/cooperative_recon:5")
    with pytest.raises(CompileLimitError, match=r"the legality factor .* reads 32 state fluents") as info:
        catalog.load(files.name)
    lines = files.domain_path.read_text().splitlines()
    assert info.value.line is not None and "support-agent(?a1, ?a2) =>" in lines[info.value.line - 1]
