"""``ippc compile`` prints the instance's normalized entropy H_MDP: 0 for deterministic dynamics, 1 when every next
value is uniform, and the action-weighted mean in between."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from client.commands.cli import main
from tests.rddl.toy import DOMAIN, INSTANCE

DETERMINISTIC = "if (flip(?b)) then KronDelta(~on(?b)) else KronDelta(on(?b))"
UNIFORM = "if (flip(?b)) then Bernoulli(0.5) else Bernoulli(0.5)"
TOY = "if (flip(?b)) then KronDelta(~on(?b)) else Bernoulli(P(?b))"


def printed_entropy(tmp_path: Path, capsys: pytest.CaptureFixture[str], cpf: str, instance: str = INSTANCE) -> float:
    assert TOY in DOMAIN
    domain, inst = tmp_path / "domain.rddl", tmp_path / "instance.rddl"
    domain.write_text(DOMAIN.replace(TOY, cpf))
    inst.write_text(instance)
    assert main(["compile", str(domain), str(inst)]) == 0
    match = re.search(r"^H_MDP\s+([0-9.]+) ", capsys.readouterr().out, re.MULTILINE)
    assert match is not None
    return float(match.group(1))


def test_deterministic_and_uniform_dynamics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert printed_entropy(tmp_path, capsys, DETERMINISTIC) == 0.0
    assert printed_entropy(tmp_path, capsys, UNIFORM) == 1.0


def test_flip_actions_make_their_box_deterministic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """P = 0.5 for both boxes; of the three flat actions (noop, flip b1, flip b2) two leave a box uniform: 2/3."""
    instance = INSTANCE.replace("non-fluents { P(b2) = 0.9; };", "non-fluents { P(b1) = 0.5; P(b2) = 0.5; };")
    assert instance != INSTANCE
    assert printed_entropy(tmp_path, capsys, TOY, instance) == pytest.approx(2 / 3, abs=1e-4)


def test_a_shipped_instance(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compile", "sysadmin_inst_mdp__1"]) == 0
    assert re.search(r"^H_MDP\s+0\.\d{4} \(normalized entropy", capsys.readouterr().out, re.MULTILINE)
