"""The shipped instances: names, provenance, licence, and discovery after a non-editable install."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from planner.rddl import catalog

ROOT = Path(__file__).resolve().parents[2]
DOMAINS = ["crossing_traffic", "elevators", "game_of_life", "navigation", "recon", "skill_teaching", "sysadmin",
           "traffic"]


def test_eighty_instances_by_competition_name() -> None:
    names = catalog.names()
    assert len(names) == 80
    assert catalog.domains() == DOMAINS
    assert names[:2] == ["crossing_traffic_inst_mdp__1", "crossing_traffic_inst_mdp__2"]
    files = catalog.find("sysadmin_inst_mdp__3")
    assert files.domain == "sysadmin" and files.index == 3
    assert "instance sysadmin_inst_mdp__3" in files.instance_path.read_text()


def test_unknown_instance_lists_close_matches() -> None:
    with pytest.raises(catalog.UnknownInstanceError, match="did you mean sysadmin_inst_mdp__1"):
        catalog.find("sysadmin_inst_mdp_1")
    with pytest.raises(catalog.UnknownInstanceError, match="names look like sysadmin_inst_mdp__3"):
        catalog.find("nothing-like-it")


def test_provenance_matches_every_shipped_file_and_licence_is_kept() -> None:
    base = ROOT / "rddl_domains" / "ippc2011"
    records = json.loads((base / "provenance.json").read_text())
    assert len(records) == 8 * 11
    for record in records:
        data = (base / record["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == record["sha256_shipped"], record["file"]
        assert b"\r" not in data
        assert record["origin"].startswith("rddlrepository 2.2")
    assert "MIT License" in (base / "LICENSE").read_text()


def test_instances_are_found_after_a_plain_non_editable_install(tmp_path: Path) -> None:
    target, source = tmp_path / "site", tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis", "tests", "bench"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--target", str(target), str(source)], check=True, timeout=300,
                   env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
    code = ("from planner.rddl import catalog; import planner; "
            "print(len(catalog.names()), catalog.find('traffic_inst_mdp__10').instance_path.is_file(), "
            "planner.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(target)},
                         capture_output=True, text=True, check=True, timeout=60).stdout.split()
    assert out[0] == "80" and out[1] == "True"
    assert out[2].startswith(str(target))
