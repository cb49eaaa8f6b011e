"""The exact optimum of a boolean instance over its reachable states, and the regret of stored episodes against it.

The exact agent enumerates the invariant-respecting states (recon_1: 2^31 of them, refused); the states reachable
from the initial one are far fewer (recon_1: 468,512), so finite-horizon backward induction over them is exact and
takes about 30 CPU s. A stored step's regret is ``V*_k(s) - Q*_k(s, a)`` (k steps left); an episode's regret, the sum
over its steps, has expectation ``V*_H(s_0) - E[return]`` (the differences telescope), so it measures a policy's
shortfall without the noise of the rewards drawn: on recon_1 its standard error over 30 episodes is about a third of
the return's. Printed per run: mean return and regret ± standard error, the regret per step (mean over episodes, the
first ``--steps``), and the paired regret difference against the first run. With ``--exact-play`` the exact policy
also plays the first run's seeds.

    python bench/reachable_regret.py --instance recon_inst_mdp__1 --run results.sqlite:9 --run mine.sqlite:1
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp

from client.results.store import StepRecord, Store
from planner.agents.determinization import Determinization
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator

_EPS = 1e-12


class ReachableOptimum:
    """``V[k]`` (H + 1, S): the optimal k-step values of the S reachable states of a boolean MDP without
    intermediates, states keyed by their bits packed into an int64 (state variable j is bit j)."""

    def __init__(self, mdp: FactoredMDP, chunk: int = 20_000) -> None:
        self.mdp = mdp
        if int(mdp.cardinality.max()) != 2 or mdp.intermediates or mdp.legality:
            raise ValueError(f"{mdp.name}: only boolean MDPs without intermediates or preconditions")
        self.det = Determinization(mdp)
        self.p_one = mdp.stacked_transitions.values[:, 1]                      # P(x' = 1) per table row
        self.weights = (1 << np.arange(mdp.n_states)).astype(np.int64)
        n_a = mdp.n_actions
        init = int((np.asarray(mdp.init_state, dtype=np.int64) * self.weights).sum())
        self.index = {init: 0}
        frontier, rows, cols, probs, rewards = [init], [], [], [], []
        while frontier:
            found: list[int] = []
            for keys in np.array_split(np.array(frontier), max(1, len(frontier) // chunk)):
                p, r = self._p_one(self._unpack(keys))
                pair, succ, prob = self._outcomes(p)
                base = np.array([self.index[k] for k in keys.tolist()])
                rewards.append((base, r))
                for k in np.unique(succ).tolist():
                    if k not in self.index:
                        self.index[k] = len(self.index)
                        found.append(k)
                rows.append(base[pair // n_a] * n_a + pair % n_a)
                cols.append(np.array([self.index[k] for k in succ.tolist()]))
                probs.append(prob)
            frontier = found
        s = len(self.index)
        t = sp.csr_matrix((np.concatenate(probs), (np.concatenate(rows), np.concatenate(cols))), shape=(s * n_a, s))
        reward = np.zeros((s, n_a))
        for base, r in rewards:
            reward[base] = r
        self.V = np.zeros((mdp.horizon + 1, s))
        for k in range(1, mdp.horizon + 1):
            self.V[k] = (reward + (t @ self.V[k - 1]).reshape(s, n_a)).max(axis=1)

    def _unpack(self, keys: np.ndarray) -> np.ndarray:
        return ((keys[:, None] >> np.arange(self.mdp.n_states)) & 1).astype(self.det.dtype)

    def _p_one(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P(x'_j = 1) (B, N_a, n) and the rewards (B, N_a) of ``states`` (B, n) under every action."""
        e = self.det.expand(states)
        p = np.empty((len(states), self.mdp.n_actions, self.mdp.n_states))
        p[:, :, self.det.dependent] = self.p_one[e.rows].transpose(0, 2, 1)
        p[:, :, self.det.independent] = self.p_one[e.fixed][:, None, :]
        return p, e.rewards

    def _outcomes(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every outcome of every (state, action) pair of ``p`` (B, N_a, n): its pair (flat index), successor key
        and probability, (X,) each."""
        flat = p.reshape(-1, p.shape[-1])
        pair = np.arange(len(flat))
        key = np.zeros(len(flat), dtype=np.int64)
        prob = np.ones(len(flat))
        for j in range(flat.shape[1]):
            q = flat[pair, j]
            split = (q > _EPS) & (q < 1 - _EPS)
            key += np.where(q >= 1 - _EPS, self.weights[j], 0)
            f = np.flatnonzero(split)
            pair = np.concatenate([pair, pair[f]])
            prob = np.concatenate([np.where(split, prob * (1 - q), prob), prob[f] * q[f]])
            key = np.concatenate([key, key[f] + self.weights[j]])
        return pair, key, prob

    def q(self, state: np.ndarray, steps: int) -> np.ndarray:
        """Q*_steps(s, .) (N_a,) of one state (n,) by one backup over V*_{steps - 1}."""
        p, r = self._p_one(np.asarray(state, dtype=self.det.dtype)[None])
        pair, succ, prob = self._outcomes(p)
        future = np.zeros(self.mdp.n_actions)
        np.add.at(future, pair, prob * self.V[steps - 1][[self.index[k] for k in succ.tolist()]])
        return r[0] + future


def _episodes(spec: str, instance: str) -> dict[int, tuple[int, float, list[StepRecord]]]:
    """``DB:RUN_ID`` -> {episode index: (seed, return, its steps)} of the run's finished episodes of ``instance``."""
    db, run = spec.rsplit(":", 1)
    with Store(db, create=False, readonly=True) as store:
        return {e.index: (e.seed, float(e.total), store.steps(e.id))
                for e in store.episodes(int(run), instance, status="ok") if e.total is not None}


def _mean_se(x: np.ndarray) -> str:
    return f"{x.mean():+.3f} ± {x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float('nan'):.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="recon_inst_mdp__1")
    parser.add_argument("--run", action="append", default=[], metavar="DB:RUN_ID", help="a stored run (repeatable)")
    parser.add_argument("--steps", type=int, default=15, help="steps of the per-step regret shown")
    parser.add_argument("--exact-play", action="store_true", help="the exact policy plays the first run's seeds")
    args = parser.parse_args()
    started = time.process_time()
    opt = ReachableOptimum(catalog.load(args.instance))
    mdp = opt.mdp
    print(f"{args.instance}: {len(opt.index)} reachable states, V*_{mdp.horizon}(s0) = {opt.V[-1][0]:.4f} "
          f"({time.process_time() - started:.0f} CPU s)")
    first: dict[int, float] | None = None
    for spec in args.run:
        episodes = _episodes(spec, args.instance)
        regret, by_step = {}, np.zeros(mdp.horizon)
        for idx, (_, _, steps) in episodes.items():
            lost = np.zeros(mdp.horizon)
            for step in steps:
                q = opt.q(step.state, mdp.horizon - step.t)
                lost[step.t] = q.max() - q[step.action]
            by_step += lost
            regret[idx] = float(lost.sum())
        returns = np.array([episodes[i][1] for i in sorted(episodes)])
        print(f"{spec}: {len(episodes)} episodes, return {_mean_se(returns)}, regret "
              f"{_mean_se(np.array([regret[i] for i in sorted(regret)]))}; per step "
              f"{np.round(by_step[:args.steps] / max(1, len(episodes)), 3).tolist()}")
        if first is None:
            first = regret
            if args.exact_play:
                played = []
                for idx in sorted(episodes):
                    sim = Simulator(mdp, episodes[idx][0])
                    state, total = sim.reset(), 0.0
                    for t in range(mdp.horizon):
                        state, reward = sim.step(state, int(np.argmax(opt.q(state, mdp.horizon - t))), t)
                        total += reward
                    played.append(total - episodes[idx][1])
                print(f"  exact policy on its seeds, paired return difference {_mean_se(np.array(played))}")
        else:
            common = sorted(set(first) & set(regret))
            print(f"  paired regret against {args.run[0]}: {_mean_se(np.array([regret[i] - first[i] for i in common]))}"
                  f" ({len(common)} episodes)")


if __name__ == "__main__":
    main()
