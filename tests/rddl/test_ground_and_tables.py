"""Grounding folds non-fluents and simplifies; tabulation prunes ignored parents and numbers action classes."""

from __future__ import annotations

import numpy as np
import pytest

from planner.rddl import catalog, compile_text
from planner.rddl import expr as E
from planner.rddl.compile import compile_mdp
from planner.rddl.ground import _Grounder, ground
from planner.rddl.parse import parse
from tests.rddl.toy import DOMAIN, INSTANCE


def _task(domain: str, instance: str = INSTANCE):
    return ground(parse(domain, instance))


def test_non_fluents_fold_to_constants() -> None:
    task = _task(DOMAIN)
    on_b2 = task.cpfs[task.state_names.index("on(b2)")]
    assert on_b2 == E.IfThenElse(E.Fluent("action", 1), E.KronDelta(E.apply("not", (E.Fluent("state", 1),))),
                                 E.Bernoulli(E.Const(0.9)))
    assert E.to_text(task.reward, task.state_names, task.action_names) == "(on(b1) + on(b2))"


def test_guarded_quantifier_keeps_only_real_parents() -> None:
    domain = DOMAIN.replace("P(box) : { non-fluent, real, default = 0.3 };",
                            "P(box) : { non-fluent, real, default = 0.3 };\n    LINK(box, box) : { non-fluent, bool, "
                            "default = false };").replace(
        "Bernoulli(P(?b))", "KronDelta(exists_{?c : box} [LINK(?c, ?b) ^ on(?c)])")
    instance = INSTANCE.replace("P(b2) = 0.9;", "P(b2) = 0.9; LINK(b1, b2);")
    task = _task(domain, instance)
    mdp = compile_mdp(task)
    assert mdp.transitions[0].parents == (0,)  # on(b1): nothing links into b1; flip reads on(b1)
    assert mdp.transitions[1].parents == (0, 1)


def test_ignored_parent_is_pruned_but_counted() -> None:
    mdp = compile_text(DOMAIN.replace("KronDelta(~on(?b))", "KronDelta(on(?b) | ~on(?b))"), INSTANCE)
    assert mdp.metadata["max_parents_folded"] == "1"
    assert mdp.max_parents == 0
    tr = mdp.transitions[0]
    assert tr.table.shape == (2, 2)
    np.testing.assert_allclose(tr.table[:, 1], [0.3, 1.0])  # class 0 (noop, flip(b2)), class 1 (flip(b1))


def test_action_classes_numbered_by_first_occurrence() -> None:
    mdp = compile_text(DOMAIN, INSTANCE)
    assert [mdp.action_name(k) for k in range(mdp.n_actions)] == ["noop", "flip(b1)", "flip(b2)"]
    assert mdp.transitions[0].action_class.tolist() == [0, 1, 0]
    assert mdp.transitions[1].action_class.tolist() == [0, 0, 1]


def test_reward_terms_split_and_constants_merge() -> None:
    domain = DOMAIN.replace("reward = sum_{?b : box} on(?b);",
                            "reward = 2 * [sum_{?b : box} (on(?b) - 0.5 * flip(?b))] + 1 - 3;")
    mdp = compile_text(domain, INSTANCE)
    labels = [term.label for term in mdp.rewards]
    assert labels == ["(2.0 * on(b1))", "(-1.0 * flip(b1))", "(2.0 * on(b2))", "(-1.0 * flip(b2))", "-2.0"]
    for state in ([0, 0], [1, 0], [1, 1]):
        for k in range(mdp.n_actions):
            expected = 2 * (sum(state) - 0.5 * mdp.actions[k].sum()) + 1 - 3
            assert np.isclose(mdp.reward(np.array(state), k), expected)


def test_state_invariants_are_grounded_to_text() -> None:
    domain = DOMAIN.replace("  reward =", "  state-invariants { [sum_{?b : box} on(?b)] <= 2; };\n  reward =")
    task = _task(domain)
    assert task.declared_invariants == ("((on(b1) + on(b2)) <= 2.0)",)


def test_functions_and_object_equality() -> None:
    # IPPC 2014 wildfire-style logistic spread from the *other* boxes (?c ~= ?b), capped below by max[.]
    domain = DOMAIN.replace(
        "Bernoulli(P(?b))",
        "Bernoulli(max[1.0 / (1.0 + exp[4.5 - sum_{?c : box} [(?c ~= ?b) ^ on(?c)]]), P(?b) / 100])")
    mdp = compile_text(domain, INSTANCE)
    tr = mdp.transitions[0]  # on(b1): parents on(b1) (through flip) and on(b2)
    assert tr.parents == (0, 1)
    noop = tr.action_class[0]
    for on_b2 in (0, 1):
        expected = max(1.0 / (1.0 + np.exp(4.5 - on_b2)), 0.003)
        np.testing.assert_allclose(tr.table[0, on_b2, noop, 1], expected, rtol=1e-12)
    capped = compile_text(domain.replace("P(?b) / 100", "P(?b) / 10"), INSTANCE)
    assert capped.transitions[0].parents == (0,)  # max[., 0.03] is 0.03 for both values of on(b2): pruned
    b2 = mdp.transitions[1]
    np.testing.assert_allclose(b2.table[0, 0, b2.action_class[0], 1], max(1 / (1 + np.exp(4.5)), 0.009))


def test_object_equality_with_constants_folds() -> None:
    domain = DOMAIN.replace("Bernoulli(P(?b))", "KronDelta(?b == b2)")
    task = _task(domain)
    assert task.cpfs[0].other == E.KronDelta(E.FALSE) and task.cpfs[1].other == E.KronDelta(E.TRUE)


@pytest.mark.parametrize("name", ["traffic_inst_mdp__2", "game_of_life_inst_mdp__4", "sysadmin_inst_mdp__3",
                                  "skill_teaching_inst_mdp__3", "recon_inst_mdp__4", "elevators_inst_mdp__2",
                                  "crossing_traffic_inst_mdp__3", "navigation_inst_mdp__2"])
def test_vectorized_guards_ground_exactly_like_the_plain_expansion(name: str,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    files = catalog.find(name)
    parsed = parse(files.domain_path.read_text(), files.instance_path.read_text())
    fast = ground(parsed)
    monkeypatch.setattr(_Grounder, "_guard_mask", lambda self, typed, body, binding: None)
    assert ground(parsed) == fast
