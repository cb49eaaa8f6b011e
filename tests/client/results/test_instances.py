"""Instance specs resolved to shipped names and files; the fingerprint of an instance's dynamics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from client.results.instances import fingerprint, parse_instance_spec
from planner.mdp import Transition
from planner.rddl import catalog
from tests.client.results.eval_fixtures import costly_mdp


def test_instance_specs_select_domains_ranges_and_names() -> None:
    def names(spec: str) -> list[str]:
        return [r.source for r in parse_instance_spec(spec)]

    sysadmin = [n for n in catalog.names() if catalog.find(n).domain == "sysadmin"]
    assert names("sysadmin") == sysadmin and len(sysadmin) == 10
    assert names("ippc2011") == catalog.names()
    assert names("sysadmin:1-3,game_of_life:1") == [f"sysadmin_inst_mdp__{k}" for k in (1, 2, 3)] + [
        "game_of_life_inst_mdp__1"]
    assert names("sysadmin:2,5-6,traffic:10") == ["sysadmin_inst_mdp__2", "sysadmin_inst_mdp__5",
                                                   "sysadmin_inst_mdp__6", "traffic_inst_mdp__10"]
    assert names("recon_inst_mdp__4, sysadmin:4,recon:4") == ["recon_inst_mdp__4", "sysadmin_inst_mdp__4"]
    every_domain = lambda k: [f"{d}_inst_mdp__{k}" for d in catalog.domains()]  # noqa: E731
    assert names("ippc2011:1") == every_domain(1)
    assert names("ippc2011:1,10") == every_domain(1) + every_domain(10)


@pytest.mark.parametrize("spec, message", [
    ("sysadmn", "unknown domain or instance in 'sysadmn'.*crossing_traffic, elevators"),
    ("sysadmn:1", "unknown domain 'sysadmn'"),
    ("sysadmin:11", "sysadmin has no instance 11 \\(it has 1-10\\)"),
    ("sysadmin:4-2", "the range 4-2 is empty"),
    ("sysadmin:x", "'x' is not an instance number"),
    ("3", "an instance number without a domain"),
    ("sysadmin,,recon", "an empty item"),
    ("missing.npz", "no such file"),
])
def test_bad_instance_specs_are_clear_errors(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_instance_spec(spec)


# --------------------------------------------------------------------------------------------- runs


def test_fingerprint_covers_the_dynamics_not_the_metadata() -> None:
    mdp = costly_mdp()
    assert fingerprint(mdp) == fingerprint(costly_mdp())
    assert fingerprint(dataclasses.replace(mdp, metadata={"domain_file": "/x"}, name="renamed")) == fingerprint(mdp)
    moved = dataclasses.replace(mdp, init_state=np.array([1, 1, 0]))
    shorter = dataclasses.replace(mdp, horizon=39)
    table = mdp.transitions[0].table.copy()
    table[0, 0] = table[0, 0][::-1]
    flipped = dataclasses.replace(mdp, transitions=(Transition(mdp.transitions[0].parents,
                                                               mdp.transitions[0].action_class, table),
                                                    *mdp.transitions[1:]))
    assert len({fingerprint(m) for m in (mdp, moved, shorter, flipped)}) == 4


def test_file_items_never_ask_for_the_optional_repository(monkeypatch: pytest.MonkeyPatch) -> None:
    """Paths hold "/" like repository names (ippc2018/academic_advising:1) do: a spec of files must resolve without
    the optional rddlrepository package."""
    from planner.rddl import repository

    def absent() -> None:
        raise AssertionError("the repository was consulted")

    monkeypatch.setattr(repository, "domains", absent)
    files = catalog.find("sysadmin_inst_mdp__1")
    refs = parse_instance_spec(f"{files.domain_path},{files.instance_path},sysadmin:2")
    assert len(refs) == 2 and refs[0].rddl_files is not None
