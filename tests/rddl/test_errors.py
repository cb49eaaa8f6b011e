"""Bad RDDL gives RDDLError naming file, line and fragment; valid but unsupported RDDL gives "unsupported: ..."."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from planner.rddl import RDDLError, UnsupportedFeatureError, catalog, compile_files, compile_text
from tests.rddl.toy import DOMAIN, INSTANCE


def test_toy_compiles() -> None:
    mdp = compile_text(DOMAIN, INSTANCE)
    assert mdp.state_names == ("on(b1)", "on(b2)") and mdp.n_actions == 3 and mdp.horizon == 10
    assert mdp.init_state.tolist() == [1, 0]
    assert mdp.next_distributions(mdp.init_state, 0)[1][1] == pytest.approx(0.9)


def _line_of(text: str, needle: str) -> int:
    return text[:text.index(needle)].count("\n") + 1


def test_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    broken = DOMAIN.replace("KronDelta(~on(?b))", "KronDelta(~on(?b)))")
    domain, instance = tmp_path / "domain.rddl", tmp_path / "instance.rddl"
    domain.write_text(broken)
    instance.write_text(INSTANCE)
    with pytest.raises(RDDLError, match=rf"domain\.rddl:{_line_of(broken, 'cpfs') + 1}: syntax error") as info:
        compile_files(domain, instance)
    assert "KronDelta" in str(info.value)


def test_syntax_error_in_instance_counts_instance_lines() -> None:
    broken = INSTANCE.replace("horizon = 10;", "horizon = ;")
    with pytest.raises(RDDLError, match=rf"<text>:instance:{_line_of(broken, 'horizon')}: syntax error"):
        compile_text(DOMAIN, broken)


def test_illegal_character_is_an_error_not_skipped() -> None:
    broken = DOMAIN.replace("sum_{?b : box} on(?b)", "sum_{?b : box} on(?b) # 2")
    with pytest.raises(RDDLError, match=rf":{_line_of(broken, 'reward')}: illegal character '#'"):
        compile_text(broken, INSTANCE)


def test_unexpected_end_of_input() -> None:
    with pytest.raises(RDDLError, match="unexpected end of input"):
        compile_text(DOMAIN.rstrip().rstrip("}"), INSTANCE)


def test_missing_file() -> None:
    with pytest.raises(RDDLError, match="cannot read RDDL file"):
        compile_files("/nonexistent/domain.rddl", "/nonexistent/instance.rddl")


@pytest.mark.parametrize("old, new, message", [
    ("instance toy_1 {\n  domain = toy_mdp;", "instance toy_1 {\n  domain = other_mdp;",
     r"instance toy_1 is for domain 'other_mdp', but the domain is 'toy_mdp'"),
    ("non-fluents = nf_toy;", "non-fluents = nf_other;", r"names non-fluents 'nf_other', but the block given is"),
    ("box : {b1, b2};", "box : {b1, b2}; crate : {c1};", r"objects of type 'crate', which domain toy_mdp does not"),
    ("init-state { on(b1); };", "init-state { in(b1); };", r"init-state sets 'in', which domain toy_mdp does not"),
    ("init-state { on(b1); };", "init-state { on(b7); };", r"argument 'b7' of on is unknown object"),
    ("init-state { on(b1); };", "init-state { P(b1) = 0.5; };", r"init-state sets 'P', which is a non-fluent"),
    ("P(b2) = 0.9;", "P(b2) = true;", r"value True of P is not a real"),
    ("  horizon = 10;\n", "", r"instance toy_1 has no horizon"),
])
def test_domain_instance_mismatch(old: str, new: str, message: str) -> None:
    assert old in INSTANCE
    with pytest.raises(RDDLError, match=message) as info:
        compile_text(DOMAIN, INSTANCE.replace(old, new))
    assert info.value.file == "<text>:instance" and info.value.line is not None


def test_missing_non_fluents_block() -> None:
    instance_only = INSTANCE[INSTANCE.index("instance toy_1"):]
    with pytest.raises(RDDLError, match=r"names non-fluents 'nf_toy', which is missing"):
        compile_text(DOMAIN, instance_only)


@pytest.mark.parametrize("old, new, message", [
    ("on(box) : { state-fluent, bool, default = false };", "on(box) : { state-fluent, int, default = 0 };",
     r"unsupported: non-boolean state-fluents \(int; only bool, enum and object ranges are\) in on"),
    ("flip(box) : { action-fluent, bool, default = false };",
     "flip(box) : { action-fluent, bool, default = false };\n    tmp(box) : { interm-fluent, real, level = 1 };",
     r"unsupported: real-valued interm-fluents \(only bool, enum and object ranges are\) in tmp"),
    ("Bernoulli(P(?b))", "Normal(P(?b), 1.0)", r"unsupported: non-Bernoulli distributions \(Normal\) in on'\(b1\)"),
    ("KronDelta(~on(?b))", "KronDelta(1 + Bernoulli(0.5))",
     r"unsupported: a random draw nested inside arithmetic or a condition in on\(b1\)"),
    ("  reward =", "  state-action-constraints { forall_{?b : box} [flip(?b) => Bernoulli(0.5)]; };\n  reward =",
     r"unsupported: random draws in state-action-constraints in toy_mdp"),
])
def test_unsupported_features(old: str, new: str, message: str) -> None:
    assert old in DOMAIN
    with pytest.raises(UnsupportedFeatureError, match=message):
        compile_text(DOMAIN.replace(old, new), INSTANCE)


def test_constraint_violated_by_non_fluents_names_it() -> None:
    files = catalog.find("game_of_life_inst_mdp__1")
    instance = files.instance_path.read_text().replace("NOISE-PROB(x1,y1) = 0.020850267;", "NOISE-PROB(x1,y1) = 1.5;")
    with pytest.raises(RDDLError, match=r"state-action-constraints statement violated by the instance's non-fluents: "
                                        r"<text>:domain:47: "
                                        r"forall_\{\?x : x_pos, \?y : y_pos\}"):
        compile_text(files.domain_path.read_text(), instance)


def test_bernoulli_probability_out_of_range() -> None:
    with pytest.raises(RDDLError, match=r"CPF of on\(b2\) gives a Bernoulli probability outside \[0, 1\]"):
        compile_text(DOMAIN, INSTANCE.replace("P(b2) = 0.9;", "P(b2) = 1.9;"))


def test_an_out_of_range_probability_names_the_state_and_action_where_it_occurs() -> None:
    """As cooperative_recon (IPPC 2018) does on states it cannot reach: the message says where, so a user can judge."""
    domain = DOMAIN.replace("Bernoulli(P(?b))", "Bernoulli(P(?b) + 0.2 * on(?b))")
    with pytest.raises(RDDLError, match=r"on\(b2\) gives a Bernoulli probability outside \[0, 1\] \(range 0 \.\. "
                                        r"1\.1\); e\.g\. p = 1\.1 where on\(b2\)=1 under noop \(unless"):
        compile_text(domain, INSTANCE)


def test_action_constraint_filters_and_noop_need_not_be_legal() -> None:
    constrained = DOMAIN.replace("  reward =", "  state-action-constraints { ~flip(b2); };\n  reward =")
    assert compile_text(constrained, INSTANCE).action_fluents == ("flip(b1)", "flip(b2)")
    assert compile_text(constrained, INSTANCE).n_actions == 2
    forced = DOMAIN.replace("  reward =", "  state-action-constraints { flip(b1) | flip(b2); };\n  reward =")
    mdp = compile_text(forced, INSTANCE)
    assert [mdp.action_name(k) for k in range(mdp.n_actions)] == ["flip(b1)", "flip(b2)"]
    assert mdp.default_action(mdp.init_state) == 0
    nothing = DOMAIN.replace("  reward =", "  state-action-constraints { flip(b1) ^ ~flip(b1); };\n  reward =")
    with pytest.raises(RDDLError, match="allow no action in any state"):
        compile_text(nothing, INSTANCE)


def test_zero_horizon() -> None:
    with pytest.raises(RDDLError, match=r"<text>:instance:\d+: horizon 0 must be at least 1"):
        compile_text(DOMAIN, INSTANCE.replace("horizon = 10;", "horizon = 0;"))


def test_domain_without_reward_section() -> None:
    start = DOMAIN.index("  reward =")
    broken = DOMAIN[:start] + DOMAIN[DOMAIN.index(";", start) + 2:]
    with pytest.raises(RDDLError, match=r"<text>:domain:1: the domain has no reward section"):
        compile_text(broken, INSTANCE)


def test_whole_problem_in_one_text_and_duplicate_blocks() -> None:
    assert compile_text(DOMAIN + INSTANCE, "").n_states == 2
    with pytest.raises(RDDLError, match=r"<text>:instance:\d+: a second domain block \(the first is in <text>:dom"):
        compile_text(DOMAIN, DOMAIN + INSTANCE)
    with pytest.raises(RDDLError, match=r"no instance block found"):
        compile_text(DOMAIN, "")


def test_windows_line_ends_are_accepted_and_lines_still_count() -> None:
    assert compile_text(DOMAIN.replace("\n", "\r\n"), INSTANCE.replace("\n", "\r\n")).n_states == 2
    broken = INSTANCE.replace("horizon = 10;", "horizon = ;").replace("\n", "\r\n")
    with pytest.raises(RDDLError, match=rf"<text>:instance:{_line_of(INSTANCE, 'horizon')}: syntax error"):
        compile_text(DOMAIN, broken)


def test_table_too_large_is_a_clear_error() -> None:
    # a sum that is not integer-valued is not decomposed into intermediates (an integer one is: test_decompose)
    domain = DOMAIN.replace("Bernoulli(P(?b))", "KronDelta((sum_{?c : box} 0.5 * on(?c)) >= 2)")
    boxes = ", ".join(f"b{k}" for k in range(1, 26))
    with pytest.raises(RDDLError, match=r"the CPF of on\(b1\) reads 25 state fluents after folding non-fluents; "
                                        r"its table would have 67108864 entries \(limit 16777216\), and no or/and "
                                        r"over operands that each read few fluents, and no integer-valued sum"):
        compile_text(domain, INSTANCE.replace("box : {b1, b2};", f"box : {{{boxes}}};"))


def test_action_fluent_default_true_is_unsupported() -> None:
    domain = DOMAIN.replace("flip(box) : { action-fluent, bool, default = false };",
                            "flip(box) : { action-fluent, bool, default = true };")
    with pytest.raises(UnsupportedFeatureError,
                       match=r"unsupported: action fluents whose default is not false in flip"):
        compile_text(domain, INSTANCE)


@pytest.mark.parametrize("old, new, message", [
    ("Bernoulli(P(?b))", "Bernoulli(P(b9))", r"<text>:domain:9: unknown object 'b9' as an argument \(in on'\(b1\)\)"),
    ("Bernoulli(P(?b))", "Bernoulli(P(?z))", r"variable \?z is not bound \(in on'\(b1\)\)"),
    ("Bernoulli(P(?b))", "Bernoulli(Q(?b))", r"unknown fluent 'Q' \(in on'\(b1\)\)"),
    ("Bernoulli(P(?b))", "Bernoulli(P(?b, ?b))", r"P takes 1 argument\(s\), got 2 \(in on'\(b1\)\)"),
])
def test_bad_expressions_name_the_cpf(old: str, new: str, message: str) -> None:
    with pytest.raises(RDDLError, match=message):
        compile_text(DOMAIN.replace(old, new), INSTANCE)


def test_latin1_bytes_in_comments_are_accepted(tmp_path: Path) -> None:
    domain, instance = tmp_path / "domain.rddl", tmp_path / "instance.rddl"
    domain.write_bytes(("// caf\xe9 r\xe9seau\n" + DOMAIN).encode("latin-1"))
    instance.write_text(INSTANCE)
    assert compile_files(domain, instance).n_states == 2


def test_action_preconditions_act_as_constraints() -> None:
    pre = DOMAIN.replace("  reward =", "  action-preconditions { ~flip(b1); };\n  reward =")
    assert compile_text(pre, INSTANCE).action_fluents == ("flip(b1)", "flip(b2)")
    assert [compile_text(pre, INSTANCE).action_name(k) for k in range(2)] == ["noop", "flip(b2)"]
    state_dependent = DOMAIN.replace("  reward =", "  action-preconditions { forall_{?b : box} [flip(?b) => on(?b)]; };"
                                                  "\n  reward =")
    mdp = compile_text(state_dependent, INSTANCE)
    line = _line_of(state_dependent, "action-preconditions {")
    assert [(f.parents, f.label.split(": ")[0]) for f in mdp.legality] == [((0,), f"<text>:domain:{line}"),
                                                                         ((1,), f"<text>:domain:{line}")]
    on = mdp.state_names.index("on(b1)")
    state = np.zeros(mdp.n_states, dtype=np.int64)
    state[on] = 1
    assert [mdp.action_name(k) for k in np.flatnonzero(mdp.legal_mask(state))] == ["noop", "flip(b1)"]


def test_zero_discount_is_refused_not_replaced() -> None:
    with pytest.raises(RDDLError, match=r"discount 0.0 is outside \(0, 1\]"):
        compile_text(DOMAIN, INSTANCE.replace("discount = 1.0;", "discount = 0.0;"))


def test_state_fluent_without_cpf() -> None:
    domain = DOMAIN.replace("flip(box) : {", "lit(box) : { state-fluent, bool, default = false };\n    flip(box) : {")
    with pytest.raises(RDDLError, match=r"<text>:domain:\d+: state fluent lit has no CPF"):
        compile_text(domain, INSTANCE)


def test_mutated_rddl_gives_rddl_errors_only() -> None:
    """Random one-character edits and short deletions: each compiles or raises RDDLError, nothing else."""
    rng = random.Random(0)
    outcomes = {"compiled": 0, "rejected": 0}
    for _ in range(400):
        texts = [DOMAIN, INSTANCE]
        which = rng.randrange(2)
        text, k = texts[which], rng.randrange(len(texts[which]))
        kind = rng.randrange(3)
        if kind == 0:
            text = text[:k] + text[k + 1:]
        elif kind == 1:
            text = text[:k] + rng.choice("(){}[];,=^|~?:-+*/<>'0 a_") + text[k:]
        else:
            text = text[:k] + text[k + rng.randrange(1, 12):]
        texts[which] = text
        try:
            compile_text(*texts)
            outcomes["compiled"] += 1
        except RDDLError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 100 and outcomes["compiled"] > 10


# ------------------------------------------------------------------------------- locations and limit hints


def test_an_unsupported_fluent_is_located_at_its_declaration_not_at_a_comment() -> None:
    """earth_observation (IPPC 2018) names a fluent in a comment long before declaring it: the error names the
    declaration's line."""
    domain = DOMAIN.replace("domain toy_mdp {\n  types { box : object; };\n  pvariables {\n",
                            "domain toy_mdp {\n  // colour(box) says which colour a box is\n"
                            "  types { box : object; };\n  pvariables {\n"
                            "    colour(box) : { state-fluent, int, default = 0 };\n")
    assert "// colour(box)" in domain and "colour(box) : {" in domain
    with pytest.raises(UnsupportedFeatureError, match=rf":{_line_of(domain, 'colour(box) : {')}: unsupported"):
        compile_text(domain, INSTANCE)


def _many_actions(max_nondef: str) -> tuple[str, str]:
    """The toy with 21 boxes (2^21 joint actions > MAX_CANDIDATES) and the given max-nondef-actions line."""
    boxes = ", ".join(f"b{k}" for k in range(1, 22))
    instance = INSTANCE.replace("box : {b1, b2};", f"box : {{{boxes}}};").replace(
        "  max-nondef-actions = 1;\n", max_nondef)
    return DOMAIN, instance


def test_the_limit_hint_names_max_nondef_actions_only_where_the_instance_has_that_line() -> None:
    with pytest.raises(RDDLError, match=r"the limit is 2000000 \(lower max-nondef-actions\)"):
        compile_text(*_many_actions("  max-nondef-actions = 20;\n"))
    for line in ("", "  max-nondef-actions = pos-inf;\n"):
        with pytest.raises(RDDLError, match=r"\(the instance does not bound concurrency with max-nondef") as info:
            compile_text(*_many_actions(line))
        assert "lower max-nondef-actions" not in str(info.value)
