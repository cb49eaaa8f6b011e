"""RDDL interm-fluents (issue 13) on a hand-written variant of the toy domain: they compile to intermediates of kind
``"interm"`` (``FactoredMDP.intermediates``) in a topological order of what their CPFs read, stochastic or not, of
their range's cardinality; the compiled model agrees with pyRDDLGym's simulator (``oracle_lifted``); conditions
that mix draws and deterministic parts (``poison(?s) & Bernoulli(p)`` in red_finned_blue_eye) give the product of
independent draws; what stays unsupported is an error at the declaration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.agents import build_agent
from planner.rddl import RDDLError, UnsupportedFeatureError, compile_files, compile_text
from planner.simulator import Simulator
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, random_states
from tests.rddl.toy import DOMAIN, INSTANCE

PVARS = "    flip(box) : { action-fluent, bool, default = false };"
# ``alpha`` reads ``beta`` and both are declared at level 1: alpha (first by name) must come after beta
INTERM = PVARS + """
    gust : { interm-fluent, wind, level = 1 };
    alpha(box) : { interm-fluent, bool, level = 1 };
    beta(box) : { interm-fluent, bool, level = 1 };"""
CPFS = """    gust = Discrete(wind, @calm : 0.5, @breeze : 0.3, @storm : 0.2);
    beta(?b) = Bernoulli(P(?b)) | (gust == @storm);
    alpha(?b) = beta(?b) & ~on(?b);
    on'(?b) = if (flip(?b) & Bernoulli(0.7)) then KronDelta(~on(?b))
              else KronDelta(alpha(?b) | (on(?b) ^ (gust ~= @storm)));"""
INTERM_DOMAIN = (DOMAIN.replace("types { box : object; };", "types { box : object; wind : {@calm, @breeze, @storm}; };")
                 .replace(PVARS, INTERM)
                 .replace("    on'(?b) = if (flip(?b)) then KronDelta(~on(?b)) else Bernoulli(P(?b));", CPFS)
                 .replace("reward = sum_{?b : box} on(?b);", "reward = (sum_{?b : box} on(?b)) + (gust == @calm);"))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("interm")
    (folder / "domain.rddl").write_text(INTERM_DOMAIN)
    (folder / "instance.rddl").write_text(INSTANCE)
    return folder / "domain.rddl", folder / "instance.rddl"


def test_interm_fluents_are_intermediates_in_topological_order(files: tuple[Path, Path]) -> None:
    mdp = compile_files(*files)
    assert mdp.intermediate_names == ("gust", "beta(b1)", "beta(b2)", "alpha(b1)", "alpha(b2)")
    assert mdp.intermediate_kinds == ("interm",) * 5
    assert mdp.extended_cardinality[mdp.n_states:].tolist() == [3, 2, 2, 2, 2]
    n = mdp.n_states
    gust, beta_b2, alpha_b2 = mdp.intermediates[0], mdp.intermediates[2], mdp.intermediates[4]
    assert gust.parents == () and np.allclose(gust.table.reshape(-1), [0.5, 0.3, 0.2])
    # beta(b2) = Bernoulli(0.9) | gust == @storm
    assert beta_b2.parents == (n,) and np.allclose(beta_b2.table[:, 0, 1], [0.9, 0.9, 1.0])
    assert alpha_b2.parents == (1, n + 2)
    # on'(b1) under flip(b1): the draw Bernoulli(0.7) in the condition mixes the branches with 0.7 and 0.3
    flip_b1 = next(k for k in range(mdp.n_actions) if mdp.action_name(k) == "flip(b1)")
    extended = np.array([1, 0, 0, 0, 0, 0, 0])  # on(b1), gust = @calm, beta and alpha false
    assert np.isclose(mdp.next_distributions(extended, flip_b1)[0, 1], 0.3)
    assert mdp.reward(extended, flip_b1) == 2.0


def test_interm_fluents_agree_with_pyrddlgym(files: tuple[Path, Path]) -> None:
    mdp = compile_files(*files)
    oracle = LiftedOracle(*files, mdp)
    rng = np.random.default_rng(5)
    result = check_against_pyrddlgym(mdp, oracle, random_states(mdp, 4, rng), list(range(mdp.n_actions)), 300)
    assert result.ok and result.n_stochastic > 0


def test_agents_play_stochastic_interm_fluents(files: tuple[Path, Path]) -> None:
    mdp = compile_files(*files)
    for name, options in (("random", {}), ("arollout", {"lookahead": 3}), ("sogbofa", {"lookahead": 3})):
        agent = build_agent(name, mdp, **options)
        sim = Simulator(mdp, seed=3)
        state, total = sim.reset(), 0.0
        agent.reset(3)
        for t in range(mdp.horizon):
            state, reward = sim.step(state, agent.act(state, mdp.horizon - t), t)
            total += reward
        assert 0.0 <= total <= 3.0 * mdp.horizon


def test_independent_draws_in_one_condition_multiply() -> None:
    two = DOMAIN.replace("else Bernoulli(P(?b))", "else Bernoulli(0.5) & Bernoulli(0.5)")
    mdp = compile_text(two, INSTANCE)
    assert np.isclose(mdp.next_distributions(mdp.init_state, 0)[1, 1], 0.25)
    either = DOMAIN.replace("else Bernoulli(P(?b))", "else ~(~Bernoulli(0.5) ^ ~Bernoulli(P(?b)))")
    assert np.isclose(compile_text(either, INSTANCE).next_distributions(mdp.init_state, 0)[1, 1], 1 - 0.5 * 0.1)


def _line(text: str, needle: str) -> int:
    return text[:text.index(needle)].count("\n") + 1


@pytest.mark.parametrize("change, message, declared", [
    (("    alpha(?b) = beta(?b) & ~on(?b);\n", ""), r"interm-fluent alpha has no CPF", "alpha(box) :"),
    (("beta(?b) = Bernoulli(P(?b)) | (gust == @storm);", "beta(?b) = Bernoulli(P(?b)) | alpha(?b);"),
     r"interm-fluent alpha\(b1\) is on a cycle of interm-fluents", "alpha(box) :"),
    (("  reward =", "  action-preconditions { forall_{?b : box} [flip(?b) => alpha(?b)]; };\n  reward ="),
     r"unsupported: an interm-fluent in action-preconditions in alpha", "alpha(box) :"),
])
def test_interm_errors_point_at_the_declaration(change: tuple[str, str], message: str, declared: str) -> None:
    assert change[0] in INTERM_DOMAIN
    text = "// alpha and beta are named in this comment first\n" + INTERM_DOMAIN.replace(*change)
    with pytest.raises(RDDLError, match=message) as info:
        compile_text(text, INSTANCE)
    assert info.value.line == _line(text, declared)
    if "unsupported" in message:
        assert isinstance(info.value, UnsupportedFeatureError)
