"""Evaluations: which (agent, options, lookahead) runs on which instances, episode seeds, and the episode loop.

``ippc evaluate`` builds an ``EvaluationPlan`` (runs x instances x episodes), skips the episodes the store already
holds, hands the rest to an episode runner (``client.results.runners``: in-process, a spawn-started process pool, or planner
daemons over Zenoh) and writes each finished episode to the store in one transaction.

Common random numbers: episode ``e`` of instance ``I`` uses the simulator seed ``episode_seed(base_seed, I, e)`` for
every agent and lookahead, and the agent is reset with that seed too (as ``planner.simulator.run_episode`` does), so
an episode is a pure function of (instance, agent options, seed) and replays exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from client.results.store import DuplicateEpisode, EpisodeRecord, InstanceRecord, RunInfo, RunKey, StepRecord, Store

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP

COLLECTION = "ippc2011"


class RunnerUnavailable(RuntimeError):
    """The episode could not be played for a reason outside the agent (a daemon died): not stored, retried later."""


# ------------------------------------------------------------------------------------------------ instances
@dataclass(frozen=True)
class InstanceRef:
    """An instance to evaluate: ``source`` is a shipped instance name or the path of a saved ``.npz`` FactoredMDP."""

    source: str

    @property
    def is_file(self) -> bool:
        return self.source.endswith(".npz")


def parse_instance_spec(spec: str) -> list[InstanceRef]:
    """Resolve ``SPEC`` to instances, in order, without duplicates.

    Items are comma separated: ``ippc2011`` (all shipped), ``sysadmin`` (its ten instances), ``sysadmin:1-3``,
    ``sysadmin:2`` and bare numbers/ranges continuing the previous domain (``sysadmin:1,3,5-6``), the same
    numbers in every domain (``ippc2011:1,5,10``), full names
    (``sysadmin_inst_mdp__3``) and ``.npz`` files written by ``ippc compile -o``.
    """
    from planner.rddl import catalog

    domains = catalog.domains()
    by_domain: dict[str, dict[int, str]] = {}
    for name in catalog.names():
        files = catalog.find(name)
        by_domain.setdefault(files.domain, {})[files.index] = name

    def bad(item: str, why: str) -> ValueError:
        return ValueError(f"instance spec {spec!r}: {why} in {item!r}; use {COLLECTION}, a domain "
                          f"({', '.join(domains)}), DOMAIN:1-10, DOMAIN:1,3,5, {COLLECTION}:1,5, a full instance name such as "
                          f"sysadmin_inst_mdp__3, or a .npz file")

    def indices(item: str, domain: str, text: str) -> list[str]:
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", text.strip())
        if not match:
            raise bad(item, f"{text!r} is not an instance number or range")
        low, high = int(match.group(1)), int(match.group(2) or match.group(1))
        if low > high:
            raise bad(item, f"the range {low}-{high} is empty")
        known = by_domain[domain]
        missing = [k for k in range(low, high + 1) if k not in known]
        if missing:
            raise bad(item, f"{domain} has no instance {missing[0]} (it has {min(known)}-{max(known)})")
        return [known[k] for k in range(low, high + 1)]

    out: list[str] = []
    current: str | None = None
    items = [item.strip() for item in spec.split(",")]
    if not spec.strip() or any(not item for item in items):
        raise bad(spec, "an empty item")
    for item in items:
        if item == COLLECTION:
            out += catalog.names()
            current = None
        elif item in domains:
            out += list(by_domain[item].values())
            current = item
        elif ":" in item:
            domain, _, rest = item.partition(":")
            if domain != COLLECTION and domain not in domains:
                raise bad(item, f"unknown domain {domain!r}")
            current = domain
            out += [name for d in (domains if domain == COLLECTION else [domain]) for name in indices(item, d, rest)]
        elif re.fullmatch(r"\d+(-\d+)?", item):
            if current is None:
                raise bad(item, "an instance number without a domain before it")
            out += [name for d in (domains if current == COLLECTION else [current]) for name in indices(item, d, item)]
        elif item.endswith(".npz"):
            if not Path(item).is_file():
                raise bad(item, f"no such file {item!r}")
            out.append(str(Path(item).resolve()))
        elif item in by_domain.get(item.split("_inst_mdp__")[0], {}).values():
            out.append(item)
        else:
            raise bad(item, "an unknown domain or instance")
    return [InstanceRef(source) for source in dict.fromkeys(out)]


def load_mdp(ref: InstanceRef) -> FactoredMDP:
    """Compile a shipped instance or load a ``.npz`` file."""
    from planner.mdp import FactoredMDP
    from planner.rddl import catalog

    return FactoredMDP.load(ref.source) if ref.is_file else catalog.load(ref.source)


def instance_name(ref: InstanceRef, mdp: FactoredMDP) -> str:
    """The name episodes are stored under: the shipped name, or the MDP's own name for a file."""
    return mdp.name if ref.is_file else ref.source


def fingerprint(mdp: FactoredMDP) -> str:
    """sha256 of what the simulation depends on: state fluents and cardinalities, flat actions, initial state,
    horizon, discount, and every transition and reward table (parents, action classes, values).

    Names, metadata (file paths, compile statistics) and invariants are left out, so a compiler change that only
    touches those, or another install location, does not change it.
    """
    digest = hashlib.sha256()
    header = {"states": list(mdp.state_names), "actions": list(mdp.action_fluents), "horizon": mdp.horizon,
              "discount": mdp.discount}
    digest.update(json.dumps(header, sort_keys=True).encode())
    arrays = [mdp.cardinality.astype(np.int64), mdp.actions.astype(np.uint8), mdp.init_state.astype(np.int64)]
    for part in (*mdp.transitions, *mdp.rewards):
        arrays += [np.asarray(part.parents, dtype=np.int64), part.action_class.astype(np.int64),
                   part.table.astype(np.float64)]
    for array in arrays:
        digest.update(repr(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def instance_record(ref: InstanceRef, mdp: FactoredMDP) -> InstanceRecord:
    """What the store keeps about an instance; a shipped one is filed under its catalog domain (``sysadmin``)."""
    from planner.rddl import catalog

    domain = mdp.domain if ref.is_file else catalog.find(ref.source).domain
    return InstanceRecord(instance_name(ref, mdp), ref.source if ref.is_file else "catalog", domain,
                          mdp.horizon, mdp.state_names, fingerprint(mdp))


def load_stored_instance(record: InstanceRecord) -> tuple[FactoredMDP, str | None]:
    """The MDP of a stored instance as it compiles now, and a warning when its fingerprint changed since."""
    mdp = load_mdp(InstanceRef(record.name if record.source == "catalog" else record.source))
    if tuple(mdp.state_names) != record.state_names or mdp.horizon != record.horizon:
        raise ValueError(f"instance {record.name} now compiles to other state fluents or another horizon than the "
                         "store's episodes were played on; replay them with the code version that produced them")
    now = fingerprint(mdp)
    if now != record.fingerprint:
        return mdp, (f"instance {record.name} now compiles to a different MDP than the one the store's episodes were "
                     f"played on (fingerprint {now[:12]} vs {record.fingerprint[:12]}); replaying with the current one")
    return mdp, None


# ------------------------------------------------------------------------------------------------ runs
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
            raise ValueError(f"--option {item!r}: expected AGENT.KEY=VALUE, e.g. vbp.damping=0.5")
        if agent not in out:
            raise ValueError(f"--option {item!r}: agent {agent!r} is not evaluated (agents: {', '.join(agents)})")
        if name == "lookahead" and takes_protocol_lookahead(agent):
            raise ValueError(f"--option {item!r}: give the lookaheads of {agent} with --lookahead")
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
                raise ValueError(f"agent {agent} plans with a lookahead: give at least one with --lookahead")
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
        raise ValueError(f"{what} {text!r}: expected comma-separated integers such as 4,9") from None
    if not values:
        raise ValueError(f"{what} {text!r}: expected at least one integer")
    return values


# ------------------------------------------------------------------------------------------------ seeds, machine
def episode_seed(base_seed: int, instance: str, index: int) -> int:
    """The simulator seed of episode ``index`` on ``instance``: 32 bits of sha256(base seed, instance, index)."""
    digest = hashlib.sha256(f"ippc-evaluate/{int(base_seed)}/{instance}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


def code_version() -> str:
    """``git describe --always --dirty`` of the source tree if it is a git checkout, else the package version."""
    root = Path(__file__).resolve().parent.parent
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


# ------------------------------------------------------------------------------------------------ episodes
@dataclass(frozen=True)
class EpisodeJob:
    """One episode to play (picklable: it crosses to spawn-started workers); ``source`` is where its MDP loads from
    (a shipped name or a ``.npz`` file), ``instance`` the name it is stored under (and asked of a daemon)."""

    run_id: int
    agent: str
    options: dict[str, Any]
    source: str
    instance: str
    index: int
    seed: int
    step_seconds: float | None = None


@dataclass(frozen=True)
class Decision:
    action: int
    seconds: float
    diagnostics: dict[str, Any] = field(default_factory=dict)


class Decider(Protocol):
    """What plays the agent's side of an episode: an in-process agent or a planner daemon session."""

    def start_episode(self, seed: int) -> None: ...

    def decide(self, t: int, state: np.ndarray, steps_left: int, step_seconds: float | None) -> Decision: ...


class AgentDecider:
    """An in-process ``planner.agents`` agent."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent

    def start_episode(self, seed: int) -> None:
        self.agent.reset(seed)

    def decide(self, t: int, state: np.ndarray, steps_left: int, step_seconds: float | None) -> Decision:
        deadline = None if step_seconds is None else time.monotonic() + step_seconds
        start = time.perf_counter()
        action = self.agent.act(state, steps_left, deadline)
        seconds = time.perf_counter() - start
        diagnostics = {k: v for k, v in self.agent.last.as_dict().items() if k not in ("action", "seconds")}
        return Decision(int(action), seconds, diagnostics)


def episode_return(rewards: Iterable[float]) -> float:
    """The return of an episode: the plain float64 sum of its rewards (what replay recomputes)."""
    return float(np.sum(np.asarray(list(rewards), dtype=np.float64)))


def failed_record(job: EpisodeJob, error: str, version: str, wall_seconds: float = 0.0,
                  steps: tuple[StepRecord, ...] = ()) -> EpisodeRecord:
    """The record of an episode that failed with ``error`` after ``steps``."""
    return EpisodeRecord(job.run_id, job.instance, job.index, job.seed, "failed", None, wall_seconds, steps, None,
                         error, version)


def play_episode(mdp: FactoredMDP, decider: Decider, job: EpisodeJob, version: str) -> EpisodeRecord:
    """Play one episode with the local simulator; an exception of the agent gives a ``failed`` record.

    ``RunnerUnavailable`` propagates (the episode is not the agent's fault and must be retried).
    """
    from planner.simulator import Simulator

    start = time.perf_counter()
    sim = Simulator(mdp, job.seed)
    state = sim.reset()
    steps: list[StepRecord] = []
    try:
        decider.start_episode(job.seed)
        for t in range(mdp.horizon):
            decision = decider.decide(t, state, mdp.horizon - t, job.step_seconds)
            nxt, reward = sim.step(state, decision.action, t)
            steps.append(StepRecord(t, state, decision.action, reward, decision.seconds, decision.diagnostics))
            state = nxt
    except RunnerUnavailable:
        raise
    except Exception as exc:  # noqa: BLE001 - any agent failure is recorded, and the evaluation goes on
        return failed_record(job, f"step {len(steps)}: {type(exc).__name__}: {exc}", version,
                             time.perf_counter() - start, tuple(steps))
    return EpisodeRecord(job.run_id, job.instance, job.index, job.seed, "ok",
                         episode_return(s.reward for s in steps), time.perf_counter() - start, tuple(steps), state,
                         None, version)


class EpisodeRunner(Protocol):
    """Plays jobs and yields their records as they finish (in any order)."""

    transport: str

    def run(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeRecord]: ...


# ------------------------------------------------------------------------------------------------ evaluation
@dataclass
class EvaluationSummary:
    planned: int = 0
    skipped: int = 0
    played: int = 0
    failed: int = 0
    duplicates: int = 0
    run_ids: list[int] = field(default_factory=list)


def plan_jobs(store: Store, specs: list[RunSpec], refs: list[InstanceRef], episodes: int, base_seed: int,
              transport: str, retry_failed: bool = False, step_seconds: float | None = None,
              mdp_dir: Path | None = None, progress: bool = False) -> tuple[list[EpisodeJob], EvaluationSummary]:
    """Register runs and instances in the store and list the episodes it does not hold yet.

    Jobs are ordered instance by instance. Every instance is compiled here once (for its fingerprint); with
    ``mdp_dir`` the compiled MDP is saved there and the jobs load that file, so workers never compile again.
    A stored episode whose seed differs from this plan's seed (another ``--seed``) is an error, not a silent mix.
    """
    from tqdm import tqdm

    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    version = code_version()
    run_ids = [store.ensure_run(spec.key, run_info(spec, transport, version)) for spec in specs]
    summary = EvaluationSummary(run_ids=run_ids)
    jobs: list[EpisodeJob] = []
    for ref in tqdm(refs, desc="compiling", unit="instance", file=sys.stderr, disable=not progress or len(refs) < 2,
                    dynamic_ncols=True, leave=False):
        mdp = load_mdp(ref)
        record = instance_record(ref, mdp)
        store.ensure_instance(record)
        source = ref.source
        if mdp_dir is not None and not ref.is_file:
            source = str(Path(mdp_dir) / f"{record.name}.npz")
            mdp.save(source)
        for spec, run_id in zip(specs, run_ids):
            existing = store.existing_episodes(run_id, record.name)
            for e in range(episodes):
                seed = episode_seed(base_seed, record.name, e)
                summary.planned += 1
                if e in existing:
                    stored_seed, status = existing[e]
                    if stored_seed != seed:
                        raise ValueError(f"{store.path} holds episode {e} of {spec.key.agent} on {record.name} with "
                                         f"seed {stored_seed}, but this evaluation's base seed gives {seed}; "
                                         "use the base seed of the stored evaluation or another --db")
                    if status == "ok" or not retry_failed:
                        summary.skipped += 1
                        continue
                jobs.append(EpisodeJob(run_id, spec.key.agent, spec.options, source, record.name, e, seed,
                                       step_seconds))
    return jobs, summary


def evaluate(store: Store, runner: EpisodeRunner, jobs: list[EpisodeJob], summary: EvaluationSummary,
             retry_failed: bool = False, progress: bool = True) -> EvaluationSummary:
    """Run ``jobs`` and write each record as it arrives (one transaction per episode); marks the runs finished."""
    from tqdm import tqdm

    with tqdm(total=summary.planned, initial=summary.skipped, unit="ep", file=sys.stderr, disable=not progress,
              dynamic_ncols=True, desc="episodes") as bar:
        for record in runner.run(jobs):
            try:
                store.write_episode(record, replace_failed=retry_failed)
            except DuplicateEpisode:  # another evaluation of the same runs stored it meanwhile: keep that one
                bar.write(f"episode {record.index} of run {record.run_id} on {record.instance} was stored meanwhile "
                          "by another evaluation; kept the stored one", file=sys.stderr)
                summary.duplicates += 1
                bar.update(1)
                continue
            summary.played += 1
            if record.status != "ok":
                summary.failed += 1
                bar.write(f"episode {record.index} of run {record.run_id} on {record.instance} failed: "
                          f"{record.error}", file=sys.stderr)
            bar.update(1)
    for run_id in summary.run_ids:
        store.mark_run_finished(run_id)
    return summary
