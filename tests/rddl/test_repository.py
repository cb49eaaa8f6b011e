"""The IPPC 2014 and 2018 instances of the optional ``rddlrepository`` package, by our names and by its own, read
where the package installed them; a clear error naming the extra when it is absent."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from client.commands.cli import main
from client.results.instances import parse_instance_spec
from planner.rddl import RDDLError, catalog, compile_text, repository

ROOT = Path(__file__).resolve().parents[2]
needs_repository = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                      "installed (pip install -e '.[domains]'; make test installs it)")


@needs_repository
def test_the_collections_and_their_names() -> None:
    names = catalog.repository_names()
    ippc2014 = [n for n in names if n.startswith("ippc2014/")]
    ippc2018 = [n for n in names if n.startswith("ippc2018/")]
    assert len(ippc2014) == 80 and len(ippc2018) == 7 * 20 and len(names) == 220
    assert {catalog.find(n).domain for n in ippc2014} == {
        f"ippc2014/{d}" for d in ("academic_advising", "crossing_traffic", "elevators", "skill_teaching", "tamarisk",
                                  "traffic", "triangle_tireworld", "wildfire")}
    assert catalog.repository_names("ippc2018/academic_advising")[:2] == ["ippc2018/academic_advising:1",
                                                                          "ippc2018/academic_advising:2"]


@needs_repository
def test_our_names_and_the_repository_names_find_the_installed_files() -> None:
    import rddlrepository

    ours, own = catalog.find("ippc2014/triangle_tireworld:3"), catalog.find("TriangleTireworld_MDP_ippc2014:3")
    assert ours == own and ours.index == 3 and ours.collection == "ippc2014"
    package = Path(rddlrepository.__file__).resolve().parent
    assert ours.instance_path.resolve().is_relative_to(package) and ours.domain_path.name == "domain.rddl"
    assert not any((ROOT / "rddl_domains").glob("ippc2014*")), "the repository's files are never copied"
    with pytest.raises(catalog.UnknownInstanceError, match="did you mean ippc2018/academic_advising"):
        catalog.find("ippc2018/academic_advisin:1")
    with pytest.raises(catalog.UnknownInstanceError, match="has instances 1-20"):
        catalog.find("ippc2018/academic_advising:21")


@needs_repository
def test_an_instance_compiles_by_name_and_specs_take_the_collections() -> None:
    mdp = catalog.load("ippc2014/academic_advising:1")
    assert mdp.domain == "academic_advising_mdp" and mdp.horizon == 40 and mdp.n_states > 0
    assert [r.source for r in parse_instance_spec("ippc2014/wildfire:1-2,4,AcademicAdvising_ippc2018:3")] == [
        "ippc2014/wildfire:1", "ippc2014/wildfire:2", "ippc2014/wildfire:4", "ippc2018/academic_advising:3"]
    assert len(parse_instance_spec("ippc2014")) == 80
    assert [r.source for r in parse_instance_spec("ippc2018:5")][:2] == ["ippc2018/academic_advising:5",
                                                                         "ippc2018/chromatic_dice:5"]


@needs_repository
def test_ippc_list_source_rddlrepository(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "--source", "rddlrepository", "--domain", "ippc2014/wildfire"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "ippc2014/wildfire:1" and out[-1] == "10 instances"
    assert main(["simulate", "ippc2014/wildfire:1", "--agent", "noop", "--episodes", "1"]) == 0
    assert re.search(r"^wildfire_inst_mdp__1 noop: -?[0-9.]+ ± 0\.000 over 1 episodes", capsys.readouterr().out,
                     re.MULTILINE)


@needs_repository
def test_evaluate_and_replay_a_repository_instance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = str(tmp_path / "store.sqlite")
    assert main(["evaluate", "--local", "--workers", "2", "--agents", "noop,random", "--instances",
                 "ippc2014/wildfire:1", "--episodes", "2", "--db", db, "--no-progress"]) == 0
    assert main(["replay", "--db", db, "--run", "2", "--verify"]) == 0
    assert "2 episodes replay identically" in capsys.readouterr().out


@needs_repository
def test_earth_observation_compiles_without_noop_and_its_errors_point_at_the_declaration() -> None:
    """IPPC 2018 earth_observation forbids noop (exactly one of its slews or take-image) and reads the state in a
    precondition: it compiles, with legality factors. It mentions its fluents in comments long before declaring
    them; an error in a precondition (a random draw made up here) names the statement's line."""
    files = catalog.find("ippc2018/earth_observation:1")
    mdp = catalog.load(files.name)
    assert mdp.legality and mdp.actions.any(axis=1).all()
    assert mdp.legal_mask(mdp.init_state).any()
    text = files.domain_path.read_text()
    broken = text.replace("take-image => slew(@east);", "take-image => Bernoulli(0.5);")
    assert broken != text
    lines = broken.splitlines()
    with pytest.raises(RDDLError, match="unsupported: random draws in action-preconditions") as info:
        compile_text(broken, files.instance_path.read_text())
    line = info.value.line
    assert line is not None and not lines[line - 1].lstrip().startswith("//")
    assert info.value.fragment and lines[line - 1].strip().startswith(info.value.fragment.strip()[:40])


def test_without_the_package_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(repository, "available", lambda: False)
    repository.domains.cache_clear()
    try:
        with pytest.raises(repository.RepositoryUnavailableError, match=r"pip install -e '\.\[domains\]'"):
            catalog.find("ippc2018/academic_advising:1")
        assert main(["list", "--source", "rddlrepository"]) == 2
    finally:
        repository.domains.cache_clear()
