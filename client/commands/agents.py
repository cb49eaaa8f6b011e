"""``ippc agents`` (the registered agents and their declared options) and ``ippc plan`` (one decision)."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from client.commands.arguments import (
    add_agent_arguments,
    add_instance_argument,
    check_lookahead,
    load_instance,
    local_agent,
)
from planner.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agents", help="list the agents and their options")
    p.add_argument("name", nargs="?", help="only this agent")
    p.set_defaults(func=run_agents)

    p = sub.add_parser("plan", help="plan one decision for the initial state and print it")
    add_instance_argument(p)
    add_agent_arguments(p, default_agent="vbp")
    p.add_argument("--steps-left", type=int, help="steps left in the episode (default: the horizon)")
    p.set_defaults(func=run_plan)


def run_agents(args: argparse.Namespace) -> int:
    from planner.agents import PRESETS, agent_class, agent_names

    names = [] if args.name in PRESETS else [args.name] if args.name else agent_names()
    for name in names:
        cls = agent_class(name)
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        print(f"{name}: {doc}")
        for opt in cls.options:
            bounds = "".join([f", >= {opt.minimum:g}" if opt.minimum is not None else "",
                              f", <= {opt.maximum:g}" if opt.maximum is not None else "",
                              f", one of {'/'.join(map(str, opt.choices))}" if opt.choices else ""])
            print(f"    {opt.name} ({opt.type.__name__}, default {opt.default!r}{bounds}): {opt.help}")
        for own, values in sorted(cls.presets.items()):
            print(f"    preset={own}: {_settings(values)}")
    for preset in [PRESETS[args.name]] if args.name in PRESETS else [] if args.name else PRESETS.values():
        print(f"preset {preset.name} (--preset {preset.name}): agent {preset.agent}, {_settings(preset.options)}: "
              f"{preset.help}")
    return 0


def _settings(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items())


def run_plan(args: argparse.Namespace) -> int:
    from planner.agents import build_agent

    mdp = load_instance(args.instance)
    name, options = local_agent(args)
    check_lookahead(options, mdp)
    steps_left = args.steps_left if args.steps_left is not None else mdp.horizon
    if not 1 <= steps_left <= mdp.horizon:
        raise UsageError(f"--steps-left must be between 1 and the horizon of {mdp.name} ({mdp.horizon}), "
                         f"got {steps_left}")
    agent = build_agent(name, mdp, **options)
    agent.reset(0)
    action = agent.act(mdp.init_state, steps_left)
    diag = agent.last
    value = "n/a" if diag.value is None else f"{diag.value:.4f}"
    print(f"instance   {mdp.name} (steps left {steps_left})")
    print(f"agent      {name} {agent.config}")
    print(f"action     {action}: {mdp.action_name(action)}")
    print(f"value      {value}")
    print(f"iterations {diag.iterations} (converged: {diag.converged})")
    print(f"seconds    {diag.seconds:.4f}")
    for key, val in sorted(diag.extra.items()):
        print(f"  {key}: {val}")
    return 0
