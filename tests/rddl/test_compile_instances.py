"""Every shipped instance compiles and validates, with the sizes the IPPC 2011 files imply; compiling is
deterministic.

Expected sizes come from reading the RDDL files (object counts, action fluents, max-nondef-actions) and from the
project brief (parents after folding non-fluents). The full pipeline, invariant finder included, runs on a few
instances by default and on all 80 under ``-m slow``; the stages without the invariant finder run on all 80.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from planner.mdp import FactoredMDP
from planner.rddl import catalog, compile_files
from planner.rddl.compile import compile_mdp
from planner.rddl.ground import ground
from planner.rddl.parse import parse

# instance -> (state fluents, legal flat actions, max parents after folding)
EXPECTED = {
    "crossing_traffic_inst_mdp__1": (18, 5, 11), "crossing_traffic_inst_mdp__10": (98, 5, 11),
    "elevators_inst_mdp__1": (13, 5, 9), "elevators_inst_mdp__10": (22, 5, 15),
    "game_of_life_inst_mdp__1": (9, 10, 9), "game_of_life_inst_mdp__10": (30, 31, 9),
    "skill_teaching_inst_mdp__1": (12, 5, 6), "skill_teaching_inst_mdp__10": (48, 17, 13),
    "sysadmin_inst_mdp__1": (10, 11, 4), "sysadmin_inst_mdp__10": (50, 51, 9),
    "traffic_inst_mdp__1": (32, 16, 5), "traffic_inst_mdp__10": (80, 16, 5),
}
TWO_ELEVATORS = {2, 3, 5, 6, 8, 9}
DEFAULT_FULL = ("sysadmin_inst_mdp__1", "elevators_inst_mdp__2", "game_of_life_inst_mdp__1",
                "navigation_inst_mdp__1", "recon_inst_mdp__1", "skill_teaching_inst_mdp__1",
                "traffic_inst_mdp__1", "crossing_traffic_inst_mdp__1")


def _stages(name: str) -> FactoredMDP:
    files = catalog.find(name)
    parsed = parse(files.domain_path.read_text(), files.instance_path.read_text(), str(files.domain_path),
                   str(files.instance_path))
    return compile_mdp(ground(parsed))


def _check(mdp: FactoredMDP, name: str) -> None:
    mdp.validate()
    files = catalog.find(name)
    assert mdp.name == name
    assert mdp.horizon == 40 and mdp.discount == 1.0
    assert int(mdp.metadata["max_parents"]) == mdp.max_parents <= int(mdp.metadata["max_parents_folded"])
    if name in EXPECTED:
        n_states, n_actions, parents = EXPECTED[name]
        assert (mdp.n_states, mdp.n_actions, int(mdp.metadata["max_parents_folded"])) == (n_states, n_actions,
                                                                                          parents)
    if files.domain == "elevators":
        assert mdp.n_actions == (25 if files.index in TWO_ELEVATORS else 5)
    if files.domain == "sysadmin":  # one reboot per computer, at most one at a time
        assert mdp.n_actions == len(mdp.action_fluents) + 1
    assert not mdp.actions[0].any()


@pytest.mark.parametrize("name", catalog.names())
def test_every_instance_compiles(name: str) -> None:
    _check(_stages(name), name)


@pytest.mark.parametrize("name", DEFAULT_FULL)
def test_full_pipeline(name: str) -> None:
    files = catalog.find(name)
    mdp = compile_files(files.domain_path, files.instance_path)
    _check(mdp, name)
    if files.domain == "elevators":  # the invariant finder is wired in: one floor per elevator
        floors = {frozenset(mdp.state_names[m] for m in inv.members) for inv in mdp.invariants
                  if inv.kind == "exactly_one"}
        assert frozenset(n for n in mdp.state_names if n.startswith("elevator-at-floor(e0,")) in floors


@pytest.mark.slow
@pytest.mark.parametrize("name", catalog.names())
def test_full_pipeline_all(name: str) -> None:
    files = catalog.find(name)
    _check(compile_files(files.domain_path, files.instance_path), name)


@pytest.mark.parametrize("name", ["elevators_inst_mdp__2", "game_of_life_inst_mdp__3", "traffic_inst_mdp__2"])
def test_compile_is_byte_deterministic(name: str, tmp_path: Path) -> None:
    files = catalog.find(name)
    first, second = tmp_path / "a.npz", tmp_path / "b.npz"
    compile_files(files.domain_path, files.instance_path).save(first)
    compile_files(files.domain_path, files.instance_path).save(second)
    assert first.read_bytes() == second.read_bytes()
    assert FactoredMDP.load(first).state_names == compile_files(files.domain_path, files.instance_path).state_names


def test_state_order_follows_object_declaration_order() -> None:
    mdp = _stages("sysadmin_inst_mdp__1")
    assert mdp.state_names == tuple(f"running(c{k})" for k in range(1, 11))
    assert mdp.action_fluents == tuple(f"reboot(c{k})" for k in range(1, 11))
    elevators = _stages("elevators_inst_mdp__1")
    names = list(elevators.state_names)
    assert names == sorted(names, key=lambda s: s.split("(")[0])  # grouped and sorted by fluent name
    assert names.index("elevator-at-floor(e0,f0)") + 1 == names.index("elevator-at-floor(e0,f1)")


def test_compile_is_deterministic_across_processes(tmp_path: Path) -> None:
    """String hashing is randomized per process; the saved bytes must not depend on it."""
    script = ("import sys; from planner.rddl import catalog; "
              "catalog.load('recon_inst_mdp__3').save(sys.argv[1])")
    outputs = []
    for seed in ("1", "2"):
        out = tmp_path / f"recon_{seed}.npz"
        env = {**os.environ, "PYTHONHASHSEED": seed}
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env, cwd=Path(__file__).parents[2])
        outputs.append(out.read_bytes())
    assert outputs[0] == outputs[1]


def test_folding_shrinks_syntactic_parent_sets() -> None:
    # sysadmin's CPF sums over every computer, traffic's quantifies over every cell: before folding they mention
    # all 50 computers / all 80 cells; after folding CONNECTED / FLOWS-INTO-CELL only the neighbours remain.
    for name, syntactic, folded in (("sysadmin_inst_mdp__10", 50, 9), ("traffic_inst_mdp__10", 80, 5)):
        mdp = _stages(name)
        assert int(mdp.metadata["max_parents_syntactic"]) == syntactic == mdp.n_states
        assert int(mdp.metadata["max_parents_folded"]) == folded
