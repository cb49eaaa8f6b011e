"""Compile limits (``planner.rddl.limits``): refused before the work they bound, named by their setting."""

from __future__ import annotations

import pytest

from planner.rddl import compile_text
from planner.rddl.limits import CompileLimitError, CompileLimits, check_parsed
from planner.rddl.parse import parse
from tests.server.rddl_texts import SYSADMIN_DOMAIN, sysadmin_instance

NAMED = (("objects", "compile_max_objects"), ("fluents", "compile_max_fluents"),
         ("table_entries", "compile_max_table_entries"))


@pytest.mark.parametrize(("limits", "match"), [
    (CompileLimits(objects=300, names=NAMED), r"lists 400 objects; the limit is 300 \(compile_max_objects\)"),
    (CompileLimits(fluents=500, names=NAMED), r"has 800 ground state and action fluents; the limit is 500 "
                                              r"\(compile_max_fluents\)"),
    (CompileLimits(table_entries=100_000, names=NAMED), r"non-fluent CONNECTED has 160000 ground entries"),
])
def test_limits_refuse_an_instance_from_its_parsed_text(limits: CompileLimits, match: str) -> None:
    parsed = parse(SYSADMIN_DOMAIN, sysadmin_instance(400))
    with pytest.raises(CompileLimitError, match=match):
        check_parsed(parsed, limits)


def test_the_table_budget_counts_every_cpt_and_reward_grid() -> None:
    text = sysadmin_instance(6)
    assert compile_text(SYSADMIN_DOMAIN, text, limits=CompileLimits(table_entries=10_000)).n_states == 6
    with pytest.raises(CompileLimitError, match=r"the CPTs and reward tables of sysadmin_6 need more than 40 entries "
                                                r"\(at the CPF of running\(c\d\)\); the limit is 40"):
        compile_text(SYSADMIN_DOMAIN, text, limits=CompileLimits(table_entries=40))
