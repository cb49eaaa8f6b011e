"""The hindsight optimum of stored episodes: per simulator seed, the best return of any action sequence when every
step's random numbers are known in advance. It bounds from above what any policy, however it plans, can score on
that seed, so it says how much room stored runs leave where the exact optimum is out of reach (traffic_1: 2^32
states, more than 2^22 reachable).

The simulator draws every step's outcome from common random numbers keyed by ``(seed, t, variable)``
(``planner.simulator.Simulator``), so an episode is a deterministic function of its actions. The optimum over action
sequences is then a forward dynamic program over the states reachable under those numbers: at step t the set of
distinct states, each with the best reward sum that reaches it. A stored return on the seed is one action sequence's,
so it is a floor: a state whose sum plus the most the remaining steps can add (``R_max`` per step, the sum of every
reward term's largest entry) is below the floor cannot end above it and is dropped. That keeps traffic_1's sets at a
few 10^5 states, about 2–9 CPU min per seed. A seed where a floor already equals ``H * R_max`` needs no search.

The mean over a run's seeds of ``hindsight - return`` is what a policy that knew the future would gain over that run
on those very episodes; a real policy gains less (the mean of the hindsight optima is above V*, often well above on
noisy domains).

    python bench/hindsight_bound.py --instance traffic_inst_mdp__1 --run candidate.sqlite:3 --run results.sqlite:11
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from client.results.store import Store
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator

_WORD = 62          # state bits per int64 word of a key


class TooLarge(ValueError):
    """More distinct states at one step than the search may hold."""


class HindsightOptimum:
    """The hindsight optimum of one boolean MDP (no intermediates, no action constraints), per simulator seed."""

    def __init__(self, mdp: FactoredMDP, max_states: int = 4_000_000) -> None:
        if np.any(np.asarray(mdp.cardinality) != 2):
            raise ValueError(f"{mdp.name}: only boolean state variables")
        if mdp.intermediates or mdp.legality:
            raise ValueError(f"{mdp.name}: only MDPs without intermediates and action constraints")
        self.mdp = mdp
        self.max_states = max_states
        self.r_max = float(sum(term.table.max() for term in mdp.rewards))     # no step's reward is above it
        words = -(-mdp.n_states // _WORD)
        self._weights = np.zeros((mdp.n_states, words), dtype=np.int64)          # (n, W): bit j into word j // 62
        self._weights[np.arange(mdp.n_states), np.arange(mdp.n_states) // _WORD] = \
            np.left_shift(1, np.arange(mdp.n_states) % _WORD)
        self.largest = 0                 # the most states held at one step by the last search

    def value(self, seed: int, floor: float = -np.inf) -> float | None:
        """The hindsight optimum of ``seed``; None when it is below ``floor`` (the search stops once no state left can
        reach the floor)."""
        mdp, sim = self.mdp, Simulator(self.mdp, seed)
        if floor >= mdp.horizon * self.r_max - 1e-9:
            return floor
        states = np.asarray(mdp.init_state, dtype=np.int8)[None]                  # (B, n)
        gains = np.zeros(1)                                                       # (B,) the best reward sums
        self.largest = 1
        for t in range(mdp.horizon):
            nexts, rewards = self._successors(states, sim.uniforms(t))
            states, gains = self._best_per_state(nexts, np.tile(gains, mdp.n_actions) + rewards)
            alive = gains + (mdp.horizon - t - 1) * self.r_max >= floor - 1e-9
            states, gains = states[alive], gains[alive]
            if not len(states):
                return None
            self.largest = max(self.largest, len(states))
            if len(states) > self.max_states:
                raise TooLarge(f"{mdp.name}, seed {seed}: {len(states)} states at step {t}, above {self.max_states}")
        return float(gains.max())

    def _successors(self, states: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next states (N_a * B, n) and rewards (N_a * B,) of ``states`` (B, n) under every action (action-major:
        row a * B + b is state b under action a) with the step's uniforms ``u`` (n,), as ``Simulator.step`` draws
        them. The tables' rows at action class 0 are looked up once; each action only shifts them."""
        mdp = self.mdp
        full = states.astype(np.int64)
        rewards, transitions = mdp.stacked_rewards, mdp.stacked_transitions
        reward_rows = rewards.batch_rows(full) if rewards.offsets.size else None             # (B, m_r)
        transition_rows = transitions.batch_rows(full)                                       # (B, n)
        nexts, gains = [], []
        for a in range(mdp.n_actions):
            gains.append(rewards.values[reward_rows + rewards.class_of[:, a], 0].sum(axis=1)
                         if reward_rows is not None else np.zeros(len(full)))
            dist = transitions.values[transition_rows + transitions.class_of[:, a]]         # (B, n, w)
            nexts.append(np.minimum((u[None, :, None] >= np.cumsum(dist, axis=2)).sum(axis=2), 1).astype(np.int8))
        return np.concatenate(nexts), np.concatenate(gains)

    def _best_per_state(self, states: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The distinct rows of ``states`` (B, n), each with its largest entry of ``gains`` (B,)."""
        keys = states.astype(np.int64) @ self._weights                                  # (B, W)
        order = np.lexsort((-gains, *keys.T[::-1]))
        keys, states, gains = keys[order], states[order], gains[order]
        first = np.ones(len(keys), dtype=bool)
        first[1:] = np.any(keys[1:] != keys[:-1], axis=1)
        return states[first], gains[first]


def _returns(spec: str, instance: str) -> dict[int, float]:
    """``DB:RUN_ID`` -> {simulator seed: return} of the run's finished episodes of ``instance``."""
    db, run = spec.rsplit(":", 1)
    with Store(db, create=False, readonly=True) as store:
        return {e.seed: float(e.total) for e in store.episodes(int(run), instance, status="ok") if e.total is not None}


def _mean_se(x: np.ndarray) -> str:
    return f"{x.mean():+.3f} ± {x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float('nan'):.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="traffic_inst_mdp__1")
    parser.add_argument("--run", action="append", required=True, metavar="DB:RUN_ID",
                        help="a stored run (repeatable): its seeds are searched, its returns are floors")
    parser.add_argument("--max-states", type=int, default=4_000_000)
    args = parser.parse_args()
    mdp = catalog.load(args.instance)
    runs = {spec: _returns(spec, args.instance) for spec in args.run}
    seeds = sorted(set().union(*runs.values()))
    opt = HindsightOptimum(mdp, args.max_states)
    hindsight: dict[int, float] = {}
    for seed in seeds:
        started = time.process_time()
        floor = max(r[seed] for r in runs.values() if seed in r)
        value = opt.value(seed, floor)
        assert value is not None                        # a stored return reached the floor
        hindsight[seed] = value
        print(f"seed {seed}: hindsight optimum {value:g} (best stored {floor:g}; {opt.largest} states, "
              f"{time.process_time() - started:.1f} CPU s)", flush=True)
    best = np.array([hindsight[s] for s in seeds])
    print(f"{args.instance}: {len(seeds)} seeds, hindsight optimum {_mean_se(best)}")
    for spec, returns in runs.items():
        common = sorted(returns)
        gap = np.array([hindsight[s] - returns[s] for s in common])
        print(f"{spec}: {len(common)} episodes, return {_mean_se(np.array([returns[s] for s in common]))}, "
              f"hindsight - return {_mean_se(gap)}")


if __name__ == "__main__":
    main()
