"""The runs of an evaluation (agent, options, lookahead), the episode seeds, and the code version and machine each
run records."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from client.results.store import RunInfo, RunKey
from planner.errors import UsageError


@dataclass(frozen=True)
class RunSpec:
    """One run to evaluate: its store key and the typed options passed to ``build_agent`` (lookahead included)."""

    key: RunKey
    options: dict[str, Any]
    config: dict[str, Any]


def takes_protocol_lookahead(agent: str) -> bool:
    """Whether ``agent`` is a lookahead planner (declares the shared ``LOOKAHEAD_OPTION``) and so runs once per
    ``--lookahead``. noop and random declare none; exact declares its own (default: the whole horizon) and runs once."""
    from planner.agents import agent_class
    from planner.agents.base import LOOKAHEAD_OPTION

    return any(opt == LOOKAHEAD_OPTION for opt in agent_class(agent).options)


def parse_agent_options(items: Iterable[str], agents: Iterable[str]) -> dict[str, dict[str, str]]:
    """``["vbp.damping=0.5", ...]`` -> ``{"vbp": {"damping": "0.5"}}``; every agent must be evaluated, and the
    lookahead of a lookahead planner comes from ``--lookahead``."""
    agents = list(agents)
    out: dict[str, dict[str, str]] = {a: {} for a in agents}
    for item in items:
        key, sep, value = item.partition("=")
        agent, dot, name = key.strip().partition(".")
        if not sep or not dot or not agent or not name:
            raise UsageError(f"--option {item!r}: expected AGENT.KEY=VALUE, e.g. vbp.damping=0.5")
        if agent not in out:
            raise UsageError(f"--option {item!r}: agent {agent!r} is not evaluated (agents: {', '.join(agents)})")
        if name == "lookahead" and takes_protocol_lookahead(agent):
            raise UsageError(f"--option {item!r}: give the lookaheads of {agent} with --lookahead")
        out[agent][name] = value.strip()
    return out


def run_specs(agents: Iterable[str], lookaheads: Iterable[int],
              options: dict[str, dict[str, str]] | None = None) -> list[RunSpec]:
    """The runs of an evaluation: one per lookahead for lookahead planners, a single one for the others.

    Options are parsed by the agents' declarations (unknown ones are an ``AgentError``); the run key keeps only the
    options that differ from their defaults, as sorted JSON, so ``vbp.seed=0`` and no option name the same run.
    """
    from planner.agents import agent_class

    lookaheads = list(lookaheads)
    specs: list[RunSpec] = []
    for agent in dict.fromkeys(agents):
        declared = {opt.name: opt for opt in agent_class(agent).options}
        given = (options or {}).get(agent, {})
        unknown = sorted(set(given) - set(declared))
        if unknown:
            from planner.agents import AgentError
            raise AgentError(f"agent {agent}: unknown option(s) {', '.join(unknown)}; options are "
                             f"{', '.join(sorted(declared)) or 'none'}")
        parsed = {name: declared[name].parse(value) for name, value in given.items()}
        canonical = json.dumps({k: v for k, v in sorted(parsed.items()) if v != declared[k].default},
                               sort_keys=True, separators=(",", ":"))
        base_config = {name: parsed.get(name, opt.default) for name, opt in sorted(declared.items())}
        if takes_protocol_lookahead(agent):
            if not lookaheads:
                raise UsageError(f"agent {agent} plans with a lookahead: give at least one with --lookahead")
            for la in dict.fromkeys(lookaheads):
                value = declared["lookahead"].parse(la)
                specs.append(RunSpec(RunKey(agent, canonical, value), {**parsed, "lookahead": value},
                                     {**base_config, "lookahead": value}))
        else:
            specs.append(RunSpec(RunKey(agent, canonical, 0), parsed, base_config))
    return specs


def parse_int_list(text: str, what: str) -> list[int]:
    """``"4,9"`` -> ``[4, 9]``; a clear error naming ``what`` otherwise."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{what} {text!r}: expected comma-separated integers such as 4,9") from None
    if not values:
        raise UsageError(f"{what} {text!r}: expected at least one integer")
    return values


def episode_seed(base_seed: int, instance: str, index: int) -> int:
    """The simulator seed of episode ``index`` on ``instance``: 32 bits of sha256(base seed, instance, index)."""
    digest = hashlib.sha256(f"ippc-evaluate/{int(base_seed)}/{instance}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


def code_version() -> str:
    """``git describe --always --dirty`` of the source tree if it is a git checkout, else the package version."""
    root = Path(__file__).resolve().parents[2]
    if (root / ".git").exists():
        try:
            out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=root, capture_output=True,
                                 text=True, timeout=10, check=True)
            return f"git:{out.stdout.strip()}"
        except (OSError, subprocess.SubprocessError):
            pass
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("ippc-planner")
    except PackageNotFoundError:
        return "unknown"


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo`` on Linux, ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def run_info(spec: RunSpec, transport: str, version: str) -> RunInfo:
    return RunInfo(spec.config, version, socket.gethostname(), cpu_name(), os.cpu_count() or 1, transport)
