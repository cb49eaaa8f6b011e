"""The runs of an evaluation (agent, options, lookahead), the episode seeds, and the code version and machine each
run records."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import subprocess
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from client.results.store import Run, RunInfo, RunKey, StoreError
from planner.errors import IPPCError, UsageError

HOSTED_PREFIX = "host:"  # the runs of the clients of ``ippc host``: host:<client-name>


@dataclass(frozen=True)
class RunSpec:
    """One run to evaluate: its store key and the typed options passed to ``build_agent`` (lookahead included)."""

    key: RunKey
    options: dict[str, Any]
    config: dict[str, Any]


def takes_protocol_lookahead(agent: str) -> bool:
    """Whether ``agent`` is a lookahead planner (declares the shared ``LOOKAHEAD_OPTION``) and so runs once per
    ``--lookahead``. noop and random declare none; exact declares its own (default: the whole horizon) and runs once."""
    from planner.agents import agent_class, resolve_agent
    from planner.agents.base import LOOKAHEAD_OPTION

    return any(opt == LOOKAHEAD_OPTION for opt in agent_class(resolve_agent(agent)[0]).options)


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


def run_key(agent: str, options: Mapping[str, Any], lookahead: int | None) -> tuple[RunKey, dict[str, Any]]:
    """The store key and the fully resolved config of ``agent`` with ``options`` (and a protocol ``lookahead``).

    The key names the fewest options giving the same configuration (``planner.agents.base.canonical_options``: the
    preset if any, and the values differing from what the defaults and the preset give), as sorted JSON, so that
    ``vbp.seed=0`` and no option name the same run; the protocol lookahead is the key's own column.
    ``AgentError`` for an unknown agent, option or preset, or a bad value.
    """
    from planner.agents import agent_class
    from planner.agents.base import canonical_options, resolve_options

    cls = agent_class(agent)
    if lookahead is None:
        return RunKey(agent, _options_json(canonical_options(cls, options)), 0), resolve_options(cls, options)
    given = {k: v for k, v in options.items() if k != "lookahead"}
    config = resolve_options(cls, {**given, "lookahead": lookahead})
    return RunKey(agent, _options_json(canonical_options(cls, given)), int(config["lookahead"])), config


def _options_json(options: Mapping[str, Any]) -> str:
    return json.dumps(dict(options), sort_keys=True, separators=(",", ":"))


def run_specs(agents: Iterable[str], lookaheads: Iterable[int],
              options: dict[str, dict[str, str]] | None = None) -> list[RunSpec]:
    """The runs of an evaluation: one per lookahead for lookahead planners, a single one for the others
    (keys and configs from ``run_key``). A name is an agent or a preset (``planner.agents.PRESETS``): a preset runs
    as its agent with its options, overridden by the options given for the preset's name."""
    from planner.agents import resolve_agent

    lookaheads = list(lookaheads)
    specs: list[RunSpec] = []
    for name in dict.fromkeys(agents):
        agent, given = resolve_agent(name, (options or {}).get(name, {}))
        if not takes_protocol_lookahead(agent):
            key, config = run_key(agent, given, None)
            specs.append(RunSpec(key, {k: config[k] for k in given}, config))
            continue
        if not lookaheads:
            raise UsageError(f"agent {name} plans with a lookahead: give at least one with --lookahead")
        for la in dict.fromkeys(lookaheads):
            key, config = run_key(agent, given, la)
            specs.append(RunSpec(key, {**{k: config[k] for k in given}, "lookahead": key.lookahead}, config))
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
    """What the store records about ``spec``'s run, with its agent's declared defaults as the values of options an
    older stored config lacks (none for a hosted client's run, ``HOSTED_PREFIX``: it has no agent here)."""
    from planner.agents import agent_class

    hosted = spec.key.agent.startswith(HOSTED_PREFIX)
    absent = {} if hosted else {opt.name: opt.default for opt in agent_class(spec.key.agent).options}
    return RunInfo(spec.config, version, socket.gethostname(), cpu_name(), os.cpu_count() or 1, transport, absent)


# ------------------------------------------------------------------------------------------------ stored runs
@dataclass(frozen=True)
class RunReview:
    """A stored run read under today's agent declarations.

    ``name_now``: the options JSON its stored config gets from ``run_key`` today (None when it cannot be read:
    ``problem`` says why); ``differences``: ``(option, stored value, today's default)`` for every option whose stored
    value is not what today's defaults (and the run's preset) give; ``dropped``: stored options the agent no longer
    declares (left out of the name).
    """

    run: Run
    name_now: str | None
    differences: tuple[tuple[str, Any, Any], ...] = ()
    dropped: tuple[str, ...] = ()
    problem: str | None = None

    @property
    def renamed(self) -> bool:
        return self.name_now is not None and self.name_now != self.run.key.options


def review_run(run: Run) -> RunReview:
    """Compare a stored run's config with today's defaults of its agent (options missing from an old config are at
    their declared defaults, which by rule reproduce the old behaviour, even where its preset now sets them). A
    hosted client's run (``HOSTED_PREFIX``) has no agent here, so its name stays as it is."""
    from planner.agents import agent_class
    from planner.agents.base import PRESET, resolve_options

    if run.key.agent.startswith(HOSTED_PREFIX):
        return RunReview(run, run.key.options)
    try:
        cls = agent_class(run.key.agent)
    except IPPCError as exc:
        return RunReview(run, None, problem=str(exc))
    declared = {opt.name for opt in cls.options}
    kept = {k: v for k, v in run.config.items() if k in declared or k == PRESET}
    dropped = tuple(sorted(set(run.config) - set(kept)))
    # an option the old config lacks was at its declared default, not at what today's preset may set
    kept = {**{opt.name: opt.default for opt in cls.options if opt.name not in kept}, **kept}
    protocol = takes_protocol_lookahead(run.key.agent)
    try:
        key, _ = run_key(run.key.agent, kept, run.key.lookahead if protocol else None)
        base = resolve_options(cls, {PRESET: kept[PRESET]} if PRESET in kept else {})
    except IPPCError as exc:
        return RunReview(run, None, dropped=dropped, problem=str(exc))
    differences = tuple((name, value, base[name]) for name, value in json.loads(key.options).items()
                        if name != PRESET)
    return RunReview(run, key.options, differences, dropped)


def relabel_plan(reviews: Iterable[RunReview]) -> dict[int, str]:
    """``{run id: new options JSON}`` for every run whose name changes under today's defaults.

    ``StoreError`` when two runs would end up with one name (they hold the same configuration): nothing is renamed.
    """
    reviews = list(reviews)
    names: dict[tuple[str, str, int], list[int]] = {}
    for review in reviews:
        key = review.run.key
        names.setdefault((key.agent, review.name_now or key.options, key.lookahead), []).append(review.run.id)
    clashes = [(name, ids) for name, ids in names.items() if len(ids) > 1]
    if clashes:
        described = "; ".join(f"runs {', '.join(map(str, ids))} would all be named "
                              f"{RunKey(*name).label}" + (f" (lookahead {name[2]})" if name[2] else "")
                              for name, ids in clashes)
        raise StoreError(f"relabelling refused, nothing changed: {described}. These runs hold the same "
                         "configuration under different names; keep them in separate stores")
    return {r.run.id: r.name_now for r in reviews if r.renamed and r.name_now is not None}
