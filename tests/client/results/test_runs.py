"""The runs of an evaluation: one per lookahead for planners, keys of non-default options, option and list
parsing."""

from __future__ import annotations

import pytest

from client.results.runs import parse_agent_options, parse_int_list, run_specs
from planner.agents import AgentError


def test_runs_per_lookahead_only_for_planners(test_agents: None) -> None:
    specs = run_specs(["noop", "test_lookahead", "random"], [4, 9])
    assert [(s.key.agent, s.key.lookahead) for s in specs] == [("noop", 0), ("test_lookahead", 4),
                                                              ("test_lookahead", 9), ("random", 0)]
    assert specs[1].options == {"lookahead": 4} and specs[1].config == {"bias": 0.0, "lookahead": 4, "seed": 0}


def test_run_keys_keep_only_non_default_options(test_agents: None) -> None:
    def key(*options: str) -> str:
        return run_specs(["test_lookahead"], [9], parse_agent_options(options, ["test_lookahead"]))[0].key.options

    assert key() == key("test_lookahead.seed=0") == key("test_lookahead.bias=0") == "{}"
    assert key("test_lookahead.bias=0.5", "test_lookahead.seed=3") == '{"bias":0.5,"seed":3}'
    with pytest.raises(AgentError, match="unknown option\\(s\\) damping; options are bias, lookahead, seed"):
        key("test_lookahead.damping=1")
    with pytest.raises(AgentError, match="option bias: 'x' is not a valid float"):
        key("test_lookahead.bias=x")


@pytest.mark.parametrize("item, message", [
    ("damping=1", "expected AGENT.KEY=VALUE"),
    ("vbp.damping=1", "agent 'vbp' is not evaluated"),
    ("arollout.lookahead=3", "give the lookaheads of arollout with --lookahead"),
])
def test_bad_option_items(item: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_agent_options([item], ["noop", "arollout"])


def test_exact_runs_once_with_its_own_lookahead_option() -> None:
    """exact declares its own lookahead (0: the whole horizon), not the planners' one: one run, settable by option."""
    [default] = run_specs(["exact"], [4, 9])
    assert default.key.lookahead == 0 and default.key.options == "{}"
    [truncated] = run_specs(["exact"], [4, 9], parse_agent_options(["exact.lookahead=5"], ["exact"]))
    assert truncated.key.lookahead == 0 and truncated.key.options == '{"lookahead":5}'
    assert [s.key.lookahead for s in run_specs(["arollout"], [4, 9])] == [4, 9]


def test_int_lists() -> None:
    assert parse_int_list("4, 9", "--lookahead") == [4, 9]
    with pytest.raises(ValueError, match="--lookahead 'four': expected comma-separated integers"):
        parse_int_list("four", "--lookahead")


def test_a_preset_runs_as_its_agent_named_by_the_preset() -> None:
    spec, = run_specs(["competition"], [4, 9], parse_agent_options(["competition.trials=50"], ["competition"]))
    assert spec.key.agent == "thts" and spec.key.lookahead == 0
    assert spec.key.options == '{"preset":"competition","trials":50}'
    assert spec.config["preset"] == "competition" and spec.config["trials"] == 50
    plain, = run_specs(["thts"], [], parse_agent_options(["thts.preset=competition"], ["thts"]))
    assert plain.key == run_specs(["competition"], [])[0].key


def test_presets_name_runs_by_the_preset_and_what_differs_from_it() -> None:
    """One place parses agent options (``planner.agents.base``): a preset is a run option like any other."""
    def spec(**given: str) -> tuple[str, dict]:
        [run] = run_specs(["vbp"], [4], {"vbp": given})
        return run.key.options, run.config

    paper, config = spec(preset="paper")
    assert paper == '{"preset":"paper"}' and config["schedule"] == "sweep" and config["lookahead"] == 4
    assert spec(preset="paper", iterations="500")[0] == paper  # the preset's own value names nothing new
    assert spec(preset="paper", iterations="7")[0] == '{"iterations":7,"preset":"paper"}'
    with pytest.raises(AgentError, match="unknown preset 'quick'; presets are fast, paper"):
        spec(preset="quick")


def test_a_stored_run_is_reviewed_under_todays_defaults(test_agents: None) -> None:
    from client.results.runs import review_run
    from client.results.store import Run, RunKey

    def stored(config: dict) -> Run:
        return Run(1, RunKey("test_lookahead", "{}", 4), config, "v", "h", "c", 1, "local", "then", None)

    same = review_run(stored({"bias": 0.0, "lookahead": 4, "seed": 0}))
    assert (same.name_now, same.renamed, same.differences, same.dropped) == ("{}", False, (), ())
    old = review_run(stored({"bias": 0.25, "lookahead": 4, "retired": 3}))  # no seed: at today's default
    assert old.name_now == '{"bias":0.25}' and old.renamed
    assert old.differences == (("bias", 0.25, 0.0),) and old.dropped == ("retired",)
    gone = review_run(Run(2, RunKey("no_such_agent", "{}", 0), {}, "v", "h", "c", 1, "local", "then", None))
    assert gone.name_now is None and "unknown agent 'no_such_agent'" in (gone.problem or "")


def test_a_stored_preset_run_is_named_with_the_options_it_lacked_at_their_declared_defaults() -> None:
    """The competition preset gained ``common_draws=true`` after runs of it were stored without that option: those
    runs played ``common_draws=false`` (its declared default), and their name under today's preset must say so."""
    from client.results.runs import review_run
    from client.results.store import Run, RunKey
    from planner.agents import agent_class
    from planner.agents.base import resolve_options

    cls = agent_class("thts")
    old = resolve_options(cls, {"preset": "competition"})
    old.update(heuristic="determinized", rollout_depth=4)
    for added in ("common_draws", "auto_depth"):
        old.pop(added)
    review = review_run(Run(1, RunKey("thts", '{"preset":"competition"}', 0), old, "v", "h", "c", 1, "local", "then",
                            None))
    assert review.name_now == ('{"common_draws":false,"heuristic":"determinized","preset":"competition",'
                               '"rollout_depth":4}')
    assert ("common_draws", False, True) in review.differences
