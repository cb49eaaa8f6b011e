"""Agent registry: ``build_agent(name, mdp, **options)`` and the declared options of every agent.

Agents are imported lazily, so building ``noop`` does not import OR-Tools.
"""

from __future__ import annotations

import importlib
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
    "thts": "planner.agents.thts:THTSAgent",
}


def agent_class(name: str) -> type[Agent]:
    """The class registered under ``name``; ``AgentError`` lists the known agents otherwise."""
    if name not in REGISTRY:
        raise AgentError(f"unknown agent {name!r}; agents are {', '.join(sorted(REGISTRY))}")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_agent(name: str, mdp: FactoredMDP, **options: Any) -> Agent:
    """Instantiate agent ``name`` for ``mdp`` with validated ``options``."""
    return agent_class(name)(mdp, **options)


def agent_names() -> list[str]:
    return sorted(REGISTRY)


__all__ = ["Agent", "AgentError", "Diagnostics", "Option", "REGISTRY", "agent_class", "agent_names", "build_agent"]
