"""Agent registry: ``build_agent(name, mdp, **options)``, the declared options of every agent, and named presets.

Agents are imported lazily, so building ``noop`` does not import OR-Tools.

A *preset* (``PRESETS``) names one complete configuration: an agent and its options (usually one of that agent's own
presets, ``preset=NAME``, so stored runs record the name). ``resolve_agent`` turns an agent or a preset name into
(agent, options), ``build_agent`` accepts either, and explicit options override a preset's.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from planner.agents.base import Agent, AgentError, Diagnostics, Option
from planner.mdp import FactoredMDP

# name -> "module:Class"
REGISTRY: dict[str, str] = {
    "noop": "planner.agents.baselines:NoopAgent",
    "random": "planner.agents.baselines:RandomAgent",
    "arollout": "planner.agents.arollout:ARolloutAgent",
    "exact": "planner.agents.exact:ExactAgent",
    "vbp": "planner.agents.vbp:VBPAgent",
    "sogbofa": "planner.agents.sogbofa:SogbofaAgent",
    "vilp": "planner.agents.vilp:VILPAgent",
    "mfvi": "planner.agents.mfvi:MFVIAgent",
    "csvi": "planner.agents.csvi:CSVIAgent",
    "thts": "planner.agents.thts:THTSAgent",
}


@dataclass(frozen=True)
class Preset:
    """A named configuration: ``agent`` with ``options``, and one line saying what it is for."""

    name: str
    agent: str
    help: str
    options: dict[str, Any] = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    "competition": Preset("competition", "thts", "the configuration we enter into IPPC, the same on every domain: "
                          "full-horizon THTS at about a second per decision (see THTSAgent.presets)",
                          {"preset": "competition"}),
}


def resolve_agent(name: str, options: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """``(agent, options)`` for an agent or a preset ``name``; a preset's options are overridden by ``options``."""
    options = dict(options or {})
    if name in PRESETS and name not in REGISTRY:
        preset = PRESETS[name]
        return preset.agent, {**preset.options, **options}
    agent_class(name)
    return name, options


def agent_class(name: str) -> type[Agent]:
    """The class registered under ``name``; ``AgentError`` lists the known agents otherwise."""
    if name not in REGISTRY:
        presets = f"; presets are {', '.join(sorted(PRESETS))}" if PRESETS else ""
        raise AgentError(f"unknown agent {name!r}; agents are {', '.join(sorted(REGISTRY))}{presets}")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_agent(name: str, mdp: FactoredMDP, **options: Any) -> Agent:
    """Instantiate agent (or preset) ``name`` for ``mdp`` with validated ``options``."""
    agent, resolved = resolve_agent(name, options)
    return agent_class(agent)(mdp, **resolved)


def agent_names() -> list[str]:
    return sorted(REGISTRY)


def preset_names() -> list[str]:
    return sorted(PRESETS)


__all__ = ["Agent", "AgentError", "Diagnostics", "Option", "PRESETS", "Preset", "REGISTRY", "agent_class",
           "agent_names", "build_agent", "preset_names", "resolve_agent"]
