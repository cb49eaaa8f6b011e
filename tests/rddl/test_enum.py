"""Enum- and object-valued fluents, ``switch`` and ``Discrete`` (issue 13): the compiled tables of a hand-written
domain (``tests/data/enum``) against pyRDDLGym's own simulator, the agents on it, value names through save/load and
pyRDDLGym's naming, and the errors for what stays unsupported or is ill-typed (file and line of the declaration).

The oracle here is pyRDDLGym's ordinary lifted ``RDDLSimulator.step``, one sample at a time (its batched oracle in
``oracle_pyrddlgym`` takes booleans only): every state variable's sampled values are compared with our
``next_distributions`` by binomial tests (``oracle_stats.compare``, family-wise false-alarm rate 1e-3), the reward
exactly, on every legal action at a fixed random subset of the states.
"""

from __future__ import annotations

import functools
import io
import itertools
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from planner.agents import build_agent
from planner.agents.exact import optimal_value
from planner.mdp import FORMAT_VERSION, VALUE_NAMES_VERSION, FactoredMDP
from planner.rddl import RDDLError, UnsupportedFeatureError, compile_files, compile_text
from planner.rddl.naming import from_pyrddlgym_name, pyrddlgym_name, pyrddlgym_value
from planner.simulator import run_episode
from tests.rddl.oracle_lifted import LiftedOracle, check_against_pyrddlgym, random_states
from tests.rddl.toy import DOMAIN as TOY_DOMAIN
from tests.rddl.toy import INSTANCE as TOY_INSTANCE

DATA = Path(__file__).resolve().parent.parent / "data" / "enum"
DOMAIN, INSTANCE = DATA / "compass_domain.rddl", DATA / "compass_instance.rddl"
N_STATES, N_SAMPLES = 4, 250


@pytest.fixture(scope="module")
def mdp() -> FactoredMDP:
    return compile_files(DOMAIN, INSTANCE)


def test_enum_fluents_are_variables_of_their_cardinality(mdp: FactoredMDP) -> None:
    assert mdp.state_names == ("facing", "robot-at", "seen(@left)", "seen(@right)", "weather")
    assert mdp.cardinality.tolist() == [4, 2, 2, 2, 3]
    assert mdp.value_names == (("@north", "@east", "@south", "@west"), ("@left", "@right"), (), (),
                               ("@sunny", "@cloudy", "@rainy"))
    # defaults and init-state: facing = @north (default), robot-at = @right, weather = @sunny (instance)
    assert mdp.init_state.tolist() == [0, 1, 0, 0, 0]
    assert [mdp.value_name(i, v) for i, v in enumerate(mdp.init_state)] == ["@north", "@right", "false", "false",
                                                                            "@sunny"]
    assert [mdp.action_name(k) for k in range(mdp.n_actions)] == [
        "noop", "go(@left)", "go(@right)", "slew(@north)", "slew(@east)", "slew(@south)", "slew(@west)", "spin"]


def test_switch_discrete_and_unnormalized_discrete_tables(mdp: FactoredMDP) -> None:
    index = {name: i for i, name in enumerate(mdp.state_names)}
    state = mdp.init_state.copy()
    state[index["weather"]] = 1  # @cloudy: UnnormDiscrete(1, 2, 1)
    dist = mdp.next_distributions(state, mdp.action_fluents.index("spin") + 1)
    assert dist[index["weather"], :3] == pytest.approx([0.25, 0.5, 0.25])
    assert dist[index["facing"], :4] == pytest.approx([0.1, 0.2, 0.3, 0.4])  # DRIFT
    state[index["facing"]] = 2  # @south, slew(@east) turns it to @west
    dist = mdp.next_distributions(state, 1 + mdp.action_fluents.index("slew(@east)"))
    assert dist[index["facing"], :4].tolist() == [0, 0, 0, 1]
    # slew(@north): Bernoulli(0.9) as an if-condition mixes @north and the current value
    dist = mdp.next_distributions(state, 1 + mdp.action_fluents.index("slew(@north)"))
    assert dist[index["facing"], :4] == pytest.approx([0.9, 0, 0.1, 0])


# ------------------------------------------------------------------------------------------ pyRDDLGym oracle
def test_initial_state_and_names_agree_with_pyrddlgym(mdp: FactoredMDP) -> None:
    oracle = LiftedOracle(DOMAIN, INSTANCE, mdp)
    obs, _ = oracle.sim.reset()
    assert sorted(obs) == sorted(oracle.keys)
    assert oracle.observe(obs).tolist() == mdp.init_state.tolist()


def test_transitions_and_rewards_agree_with_pyrddlgym(mdp: FactoredMDP) -> None:
    states = random_states(mdp, N_STATES, np.random.default_rng(3))
    result = check_against_pyrddlgym(mdp, LiftedOracle(DOMAIN, INSTANCE, mdp), states, list(range(mdp.n_actions)),
                                     N_SAMPLES)
    assert result.ok, f"{int(result.failed.sum())} of {result.n_stochastic + result.n_deterministic} differ"
    assert result.n_stochastic > 0


# ------------------------------------------------------------------------------------------------- agents
def _brute_force_value(mdp: FactoredMDP, steps: int) -> float:
    """max_a E[sum of rewards] from the initial state over ``steps`` decisions, by enumerating every state (in
    ``itertools.product`` order, which is the C order of an array of shape ``cardinality``)."""
    cards = [int(c) for c in mdp.cardinality]
    every = [np.array(s) for s in itertools.product(*(range(c) for c in cards))]
    joint = np.empty((len(every), mdp.n_actions, len(every)))
    reward = np.empty((len(every), mdp.n_actions))
    for k, s in enumerate(every):
        for a in range(mdp.n_actions):
            dist = mdp.next_distributions(s, a)
            joint[k, a] = functools.reduce(np.multiply.outer, [dist[i, :c] for i, c in enumerate(cards)]).ravel()
            reward[k, a] = mdp.reward(s, a)
    value = np.zeros(len(every))
    for _ in range(steps):
        value = (reward + joint @ value).max(axis=1)
    return float(value[int(np.ravel_multi_index(tuple(mdp.init_state), cards))])


def test_exact_agent_equals_brute_force_backward_induction(mdp: FactoredMDP) -> None:
    assert optimal_value(mdp, mdp.init_state, 3) == pytest.approx(_brute_force_value(mdp, 3))


@pytest.mark.parametrize("agent", ["exact", "vbp", "arollout", "random"])
def test_agents_play_episodes_within_the_value_ranges(mdp: FactoredMDP, agent: str) -> None:
    episode = run_episode(mdp, build_agent(agent, mdp, **({} if agent in ("exact", "random") else
                                                            {"lookahead": 3})), seed=4)
    assert episode.states.shape == (mdp.horizon + 1, mdp.n_states)
    assert np.all((episode.states >= 0) & (episode.states < mdp.cardinality))
    assert np.all((episode.actions >= 0) & (episode.actions < mdp.n_actions))
    assert episode.total == pytest.approx(sum(mdp.reward(s, a) for s, a in zip(episode.states, episode.actions,
                                                                                strict=False)))


# ---------------------------------------------------------------------------------------- storage, names
def test_value_names_survive_save_and_load_as_format_version_2(mdp: FactoredMDP) -> None:
    buf = io.BytesIO()
    mdp.save(buf)
    header = json.loads(zipfile.ZipFile(io.BytesIO(buf.getvalue())).read("header.json"))
    assert header["format_version"] == VALUE_NAMES_VERSION != FORMAT_VERSION
    again = FactoredMDP.load(io.BytesIO(buf.getvalue()))
    assert again.value_names == mdp.value_names and again.cardinality.tolist() == mdp.cardinality.tolist()
    second = io.BytesIO()
    again.save(second)
    assert second.getvalue() == buf.getvalue()


def test_boolean_instances_keep_format_version_1() -> None:
    toy = compile_text(TOY_DOMAIN, TOY_INSTANCE)
    buf = io.BytesIO()
    toy.save(buf)
    header = json.loads(zipfile.ZipFile(io.BytesIO(buf.getvalue())).read("header.json"))
    assert toy.value_names == () and header["format_version"] == FORMAT_VERSION and "value_names" not in header


def test_pyrddlgym_names_of_enum_arguments_and_values() -> None:
    assert pyrddlgym_name("slew(@east)") == "slew___east" and pyrddlgym_value("@east") == "east"
    assert pyrddlgym_value("c1") == "c1"
    assert from_pyrddlgym_name("slew___east", {"@east", "@west"}) == "slew(@east)"
    assert from_pyrddlgym_name("running___c1", {"@east"}) == "running(c1)"


# --------------------------------------------------------------------------------------- object-valued
OBJECTS_DOMAIN = """
domain robots_mdp {
    types { cell : object; };
    pvariables {
        HOME : { non-fluent, cell, default = c1 };
        at : { state-fluent, cell, default = c1 };
        visited(cell) : { state-fluent, bool, default = false };
        go(cell) : { action-fluent, bool, default = false };
    };
    cpfs {
        at' = if (go(c2)) then c2 else if (go(c3)) then Discrete(cell, c1 : 0.5, c3 : 0.5) else at;
        visited'(?c) = visited(?c) | (at == ?c);
    };
    reward = (at == HOME) + sum_{?c : cell} [ visited(?c) ];
}
"""
OBJECTS_INSTANCE = """
non-fluents robots_nf { domain = robots_mdp; objects { cell : { c1, c2, c3 }; }; non-fluents { HOME = c3; }; }
instance robots_inst { domain = robots_mdp; non-fluents = robots_nf; init-state { at = c2; };
    max-nondef-actions = 1; horizon = 4; }
"""


def test_object_valued_fluents_range_over_the_instance_objects() -> None:
    robots = compile_text(OBJECTS_DOMAIN, OBJECTS_INSTANCE)
    at = robots.state_names.index("at")
    assert robots.cardinality[at] == 3 and robots.value_names[at] == ("c1", "c2", "c3")
    assert robots.init_state[at] == 1
    go = {f: 1 + k for k, f in enumerate(robots.action_fluents)}
    assert robots.next_distributions(robots.init_state, go["go(c3)"])[at].tolist() == [0.5, 0.0, 0.5]
    assert robots.next_distributions(robots.init_state, 0)[at].tolist() == [0.0, 1.0, 0.0]
    visited = robots.state_names.index("visited(c2)")
    assert robots.next_distributions(robots.init_state, 0)[visited].tolist()[:2] == [0.0, 1.0]
    state = robots.init_state.copy()
    state[at] = 2
    assert robots.reward(state, 0) == 1.0 and robots.reward(robots.init_state, 0) == 0.0


# ---------------------------------------------------------------------------------------------- errors
def _line(text: str, needle: str) -> int:
    return text[:text.index(needle)].count("\n") + 1


COMPASS = DOMAIN.read_text()
CPF_OF_WEATHER = "weather' ="


@pytest.mark.parametrize("old, new, message", [
    ("weather' =\n            switch (weather) {",
     "weather' =\n            switch (facing) {", r"switch on type 'dir' has case '@sunny' of type 'sky'"),
    ("(facing == TARGET)", "(facing == @sunny)", r"== compares type 'dir' with type 'sky' \(in reward\)"),
    ("(facing == TARGET)", "(facing + 1)", r"operator \+ applied to a value of type 'dir'"),
    ("Discrete(sky, @sunny : 0.1, @cloudy : 0.4, @rainy : 0.5)", "Discrete(sky, @sunny : 0.2, @cloudy : 0.4, "
     "@rainy : 0.5)", r"the CPF of weather gives Discrete probabilities that do not sum to 1 \(sums 1 \.\. 1\.1\); "
     r"e\.g\. probabilities = \[0\.2, 0\.4, 0\.5\] where weather=2"),
    ("case @south : @west, default : @north }", "case @south : @west }",
     r"switch on type 'dir' has no default and no case for @west"),
    ("else facing;", "else weather;", r"branches of an if-then-else or switch give a value of type 'dir' and a "
                                      r"value of type 'sky'"),
    ("else facing;", "else true;", r"branches of an if-then-else or switch give a value of type 'dir' and a bool"),
    ("Discrete(sky, @sunny : 0.7, @cloudy : 0.3, @rainy : 0.0)", "Discrete(sky, @sunny : 0.7, @north : 0.3)",
     r"Discrete\(sky, \.\.\.\) lists '@north', a value of type 'dir'"),
    ("Discrete(sky, @sunny : 0.1, @cloudy", "Discrete(sky, @sunny : otherwise, @cloudy",
     f":{_line(COMPASS, CPF_OF_WEATHER)}: " + r"unsupported: Discrete with an 'otherwise' probability in weather'"),
])
def test_ill_typed_enum_expressions_are_errors(old: str, new: str, message: str, tmp_path: Path) -> None:
    assert old in COMPASS
    domain = tmp_path / "domain.rddl"
    domain.write_text(COMPASS.replace(old, new))
    with pytest.raises(RDDLError, match=message):
        compile_files(domain, INSTANCE)


@pytest.mark.parametrize("old, new, feature", [
    ("spin       : { action-fluent, bool, default = false };", "spin       : { action-fluent, sky, default = @sunny };",
     "enum/object-valued action-fluents in spin"),
    ("weather    : { state-fluent, sky, default = @cloudy };", "weather    : { state-fluent, int, default = 0 };",
     r"non-boolean state-fluents \(int; only bool, enum and object ranges are\) in weather"),
    ("weather    : { state-fluent, sky, default = @cloudy };",
     "weather    : { state-fluent, sky, default = @cloudy };\n        gust : { interm-fluent, int, level = 1 };",
     "int-valued interm-fluents"),
])
def test_unsupported_fluents_point_at_their_declaration(old: str, new: str, feature: str, tmp_path: Path) -> None:
    text = "// a comment naming spin, weather and gust first\n" + COMPASS.replace(old, new)
    domain = tmp_path / "domain.rddl"
    domain.write_text(text)
    with pytest.raises(UnsupportedFeatureError, match=f"unsupported: {feature}") as info:
        compile_files(domain, INSTANCE)
    declared = new.splitlines()[-1].strip()
    assert info.value.line == _line(text, declared)


def test_bad_enum_values_in_the_instance_name_the_type(tmp_path: Path) -> None:
    instance = tmp_path / "instance.rddl"
    instance.write_text(INSTANCE.read_text().replace("weather = @sunny;", "weather = @north;"))
    with pytest.raises(RDDLError, match=r"init-state: value '@north' of weather is not a value of type 'sky' \(its "
                                        r"values: @sunny, @cloudy, @rainy\)"):
        compile_files(DOMAIN, instance)
