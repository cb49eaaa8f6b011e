"""Replay: re-simulate stored episodes from their stored seed and actions, verify them or show them.

The simulator draws its uniforms from (seed, t, variable) only, so feeding the stored actions back reproduces the
stored trajectory exactly when the store, the instance and the simulator are intact; the first difference (a state
fluent, a reward, the return) is reported by step and fluent name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from client.results.episodes import episode_return
from client.results.instances import load_stored_instance
from client.results.store import COUNTED, StepRecord, Store, StoredEpisode
from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP


@dataclass(frozen=True)
class Replayed:
    """A re-simulated trajectory: ``states`` (k+1, n), ``rewards`` (k,); ``error`` if step k could not be played."""

    states: np.ndarray
    rewards: np.ndarray
    error: str | None = None


def resimulate(mdp: FactoredMDP, seed: int, actions: Sequence[int]) -> Replayed:
    """Play ``actions`` from the initial state with simulator seed ``seed``."""
    from planner.simulator import Simulator

    sim = Simulator(mdp, seed)
    state = sim.reset()
    states: list[np.ndarray] = [state]
    rewards: list[float] = []
    for t, action in enumerate(actions):
        try:
            state, reward = sim.step(state, int(action), t)
        except ValueError as exc:
            return Replayed(np.array(states), np.array(rewards, dtype=np.float64), f"step {t}: {exc}")
        states.append(state)
        rewards.append(reward)
    return Replayed(np.array(states), np.array(rewards, dtype=np.float64))


def _state_difference(mdp: FactoredMDP, stored: np.ndarray, replayed: np.ndarray) -> str | None:
    if stored.shape != replayed.shape:
        return f"the stored state has {stored.size} fluents, the instance {replayed.size}"
    diff = np.flatnonzero(stored != replayed)
    if diff.size == 0:
        return None
    i = int(diff[0])
    more = f" (and {diff.size - 1} more fluents)" if diff.size > 1 else ""
    return f"fluent {mdp.state_names[i]} is {int(stored[i])} in the store but {int(replayed[i])} on replay{more}"


def first_difference(mdp: FactoredMDP, episode: StoredEpisode, steps: Sequence[StepRecord]) -> str | None:
    """The first place where the stored episode and its re-simulation differ, or None when they are identical.

    Checked in order: the step numbering and count (a full horizon for an ``ok`` episode; for a ``cut`` one the step
    it was cut at, before the horizon); at every step t the state s_t, the reward R(s_t, a_t) and that the action is
    legal; then the final state and the return (of the steps played, for a cut episode).
    """
    if [s.t for s in steps] != list(range(len(steps))):
        return "the stored steps are not numbered 0, 1, 2, ..."
    if episode.status == "ok" and len(steps) != mdp.horizon:
        return f"the episode has {len(steps)} stored steps, the horizon is {mdp.horizon}"
    if episode.status == "cut" and not (episode.cut_at is not None and len(steps) == episode.cut_at < mdp.horizon):
        return (f"the episode was cut at step {episode.cut_at} ({episode.cut_reason}) but has {len(steps)} stored "
                f"steps (horizon {mdp.horizon})")
    replay = resimulate(mdp, episode.seed, [s.action for s in steps])
    for t, step in enumerate(steps):
        if t >= len(replay.states):
            break
        diff = _state_difference(mdp, step.state, replay.states[t])
        if diff:
            return f"step {t}: {diff}"
        if t == len(replay.rewards):
            break
        if step.reward != replay.rewards[t]:
            return (f"step {t}: reward {step.reward!r} in the store but {float(replay.rewards[t])!r} on replay "
                    f"(action {step.action}: {mdp.action_name(step.action)})")
    if replay.error:
        return f"{replay.error} (stored action is not legal)"
    if episode.final_state is not None:
        diff = _state_difference(mdp, episode.final_state, replay.states[-1])
        if diff:
            return f"final state after step {len(steps) - 1}: {diff}"
    if episode.status in COUNTED and episode.total != episode_return(replay.rewards):
        return f"return {episode.total!r} in the store but {episode_return(replay.rewards)!r} on replay"
    return None


def describe_trajectory(mdp: FactoredMDP, episode: StoredEpisode, replay: Replayed,
                        actions: Sequence[int]) -> Iterator[str]:
    """Readable lines: the true fluents of s_0, then per step the action, the reward and the fluents that changed."""
    boolean = bool(np.all(mdp.cardinality == 2))

    def fluents(state: np.ndarray) -> str:
        if boolean:
            return ", ".join(n for n, v in zip(mdp.state_names, state, strict=True) if v) or "(none true)"
        return ", ".join(f"{n}={int(v)}" for n, v in zip(mdp.state_names, state, strict=True))

    cut = f" at step {episode.cut_at} ({episode.cut_reason})" if episode.status == "cut" else ""
    yield (f"episode {episode.index} of run {episode.run_id} on {episode.instance}: seed {episode.seed}, "
           f"status {episode.status}{cut}, return {episode.total}")
    yield f"  s0: {fluents(replay.states[0])}"
    for t, reward in enumerate(replay.rewards):
        before, after = replay.states[t], replay.states[t + 1]
        changed = np.flatnonzero(before != after)
        if boolean:
            change = " ".join(("+" if after[i] else "-") + mdp.state_names[i] for i in changed)
        else:
            change = " ".join(f"{mdp.state_names[i]}:{int(before[i])}->{int(after[i])}" for i in changed)
        yield f"  t={t:<3d} {mdp.action_name(int(actions[t])):30s} reward {reward:10.4f}   {change or '(no change)'}"
    if replay.error:
        yield f"  {replay.error}"
    yield f"  return on replay {episode_return(replay.rewards):.6f}"


def mdp_for(store: Store, instance: str, warn: Callable[[str], None] | None = None) -> FactoredMDP:
    """The MDP of a stored instance as it compiles now; ``warn`` hears when its fingerprint differs from the
    stored one (a store from before schema v2 has none: the instance is then compiled from its name)."""
    record = store.instance(instance)
    if record is None:
        from client.results.instances import InstanceRef, load_mdp
        return load_mdp(InstanceRef(instance))
    mdp, warning = load_stored_instance(record)
    if warning and warn:
        warn(warning)
    return mdp


def select_episodes(store: Store, run_id: int | None, index: int | None = None, instance: str | None = None,
                    sample: int | None = None, seed: int = 0) -> list[StoredEpisode]:
    """The episodes of run ``run_id`` (optionally one index, one instance), or with ``sample`` N of them drawn
    uniformly without replacement (by ``np.random.default_rng(seed)``, from every run when ``run_id`` is None), in
    store order; a clear error when there are none or the arguments do not name a selection."""
    if run_id is None and sample is None:
        raise UsageError("name a run with --run, or draw episodes from every run with --sample N")
    if sample is not None and sample < 1:
        raise UsageError(f"--sample must be at least 1 (got {sample})")
    if run_id is not None:
        store.run(run_id)
    episodes = [e for e in store.episodes(run_id=run_id, instance=instance) if index is None or e.index == index]
    if not episodes:
        what = f"episode {index}" if index is not None else "episodes"
        where = f" on {instance}" if instance else ""
        owner = f"run {run_id}" if run_id is not None else "the store"
        raise UsageError(f"{owner} has no {what}{where} in {store.path}")
    if sample is not None and sample < len(episodes):
        chosen = np.random.default_rng(seed).choice(len(episodes), size=sample, replace=False)
        episodes = [episodes[i] for i in sorted(chosen)]
    return episodes
