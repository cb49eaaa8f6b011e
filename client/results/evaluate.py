"""The evaluation loop: ``plan_jobs`` registers the runs and instances and lists the episodes the store does not hold
yet; ``evaluate`` hands them to an episode runner (``client.results.runners``: in-process, a spawn-started process
pool, or planner daemons over Zenoh) and writes each finished episode to the store in one transaction.

Common random numbers: episode ``e`` of instance ``I`` uses the simulator seed ``episode_seed(base_seed, I, e)``
(``client.results.runs``) for every agent and lookahead, and the agent is reset with that seed too (as
``planner.simulator.run_episode`` does), so an episode is a pure function of (instance, agent options, seed) and
replays exactly.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from client.results.episodes import EpisodeJob, EpisodeRunner
from client.results.instances import InstanceRef, instance_record, load_mdp
from client.results.runs import RunSpec, code_version, episode_seed, run_info
from client.results.store import COUNTED, DuplicateEpisode, Store, StoreError
from planner.errors import UsageError


@dataclass
class EvaluationSummary:
    planned: int = 0
    skipped: int = 0
    played: int = 0
    failed: int = 0
    overruns: int = 0           # decisions a daemon answered with noop after a deadline overrun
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
        raise UsageError(f"--episodes must be at least 1, got {episodes}")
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
            source = str(Path(mdp_dir) / mdp_file_name(record.name))
            mdp.save(source)
        for spec, run_id in zip(specs, run_ids, strict=True):
            existing = store.existing_episodes(run_id, record.name)
            for e in range(episodes):
                seed = episode_seed(base_seed, record.name, e)
                summary.planned += 1
                if e in existing:
                    stored_seed, status = existing[e]
                    if stored_seed != seed:
                        raise StoreError(f"{store.path} holds episode {e} of {spec.key.agent} on {record.name} with "
                                         f"seed {stored_seed}, but this evaluation's base seed gives {seed}; "
                                         "use the base seed of the stored evaluation or another --db")
                    if status in COUNTED or not retry_failed:  # a result (ok, cut) is never played again
                        summary.skipped += 1
                        continue
                jobs.append(EpisodeJob(run_id, spec.key.agent, spec.options, source, record.name, e, seed,
                                       step_seconds, ref.rddl_files))
    return jobs, summary


def mdp_file_name(instance: str) -> str:
    """A file name for the compiled MDP of ``instance``: repository names (``ippc2018/academic_advising:1``) hold
    characters a file name cannot, so they are replaced, and a digest of the name keeps distinct names apart."""
    import hashlib
    import re

    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", instance)
    return safe + ".npz" if safe == instance else f"{safe}-{hashlib.sha256(instance.encode()).hexdigest()[:10]}.npz"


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
            summary.overruns += sum("fallback" in step.diagnostics for step in record.steps)
            if record.status != "ok":
                summary.failed += 1
                bar.write(f"episode {record.index} of run {record.run_id} on {record.instance} failed: "
                          f"{record.error}", file=sys.stderr)
            bar.update(1)
    for run_id in summary.run_ids:
        store.mark_run_finished(run_id)
    return summary
