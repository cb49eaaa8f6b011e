"""The exact optimum of an instance over its reachable (or invariant-respecting) states, and the regret of stored
episodes against it.

The exact agent enumerates the invariant-respecting states (recon_1: 2^31 of them, refused); the states reachable
from the initial one are far fewer (recon_1: 468,512), so finite-horizon backward induction over them is exact and
takes about 30 CPU s. A stored step's regret is ``V*_k(s) - Q*_k(s, a)`` (k steps left); an episode's regret, the sum
over its steps, has expectation ``V*_H(s_0) - E[return]`` (the differences telescope), so it measures a policy's
shortfall without the noise of the rewards drawn: on recon_1 its standard error over 30 episodes is about a third of
the return's. Printed per run: mean return and regret ± standard error, the regret per step (mean over episodes, the
first ``--steps``), and the paired regret difference against the first run. With ``--exact-play`` the exact policy
also plays the first run's seeds. With ``--space invariant`` Q* comes from the exact agent's factored backward
induction over the invariant-respecting states instead (``planner.agents.exact``, at most 2^22 of them: the instances
of the optima table's ``invariant`` rows, any domain), so every instance with a shipped V*_40 has a regret (on
game_of_life_5, 5 episodes: the preset's regret 3.59 ± 0.48 against returns' SE of 12).

    python bench/reachable_regret.py --instance recon_inst_mdp__1 --run results.sqlite:9 --run mine.sqlite:1
    python bench/reachable_regret.py --instance game_of_life_inst_mdp__5 --space invariant --run results.sqlite:3
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np
import scipy.sparse as sp

from client.results.store import StepRecord, Store
from planner.agents.determinization import Determinization
from planner.agents.exact import ExactSolver, optimal_value, solver_for
from planner.mdp import FactoredMDP
from planner.rddl import catalog
from planner.simulator import Simulator

_EPS = 1e-12
_WORD = 62                  # state bits per int64 word of a key (bit j of the state is bit j % 62 of word j // 62)


class TooLarge(ValueError):
    """The reachable states, their transitions or the CPU time they need exceed the limits given."""


class ReachableOptimum:
    """``V[k]`` (H + 1, S): the optimal k-step values of the S states of a boolean MDP without intermediates that
    are reachable from its initial state (row 0), found breadth first; a state's key is its bits packed into
    ``ceil(n / 62)`` int64 words, as bytes.

    ``chunk`` states are expanded at a time, fewer where their outcomes would exceed ``max_outcomes``. Raises
    ``TooLarge`` as soon as more than ``max_states`` states are found (also when one state-action pair alone has
    that many outcomes), the transitions exceed ``max_transitions`` or the search has taken ``max_cpu`` process CPU
    seconds."""

    def __init__(self, mdp: FactoredMDP, chunk: int = 20_000, max_states: int | None = None,
                 max_transitions: int = 150_000_000, max_outcomes: int = 4_000_000,
                 max_cpu: float | None = None) -> None:
        self.mdp = mdp
        if int(mdp.cardinality.max()) != 2 or mdp.intermediates or mdp.legality:
            raise ValueError(f"{mdp.name}: only boolean MDPs without intermediates or preconditions")
        self.max_states, self.max_outcomes = max_states, max_outcomes
        self.det = Determinization(mdp)
        self.p_one = mdp.stacked_transitions.values[:, 1]                      # P(x' = 1) per table row
        bit = np.arange(mdp.n_states)
        self.word, self.weights = bit // _WORD, (1 << (bit % _WORD)).astype(np.int64)
        self.n_words = int(self.word[-1]) + 1 if mdp.n_states else 1
        n_a = mdp.n_actions
        begin = time.process_time()
        init = self._keys(self._pack(np.asarray(mdp.init_state, dtype=np.int64)[None]))[0]
        self.index = {init: 0}
        frontier: list[bytes] = [init]
        rows, cols, probs, rewards = [], [], [], []
        transitions = 0
        index_type = np.int32 if (max_states or 2**62) * max(1, n_a) < 2**31 else np.int64
        while frontier:
            found: list[bytes] = []
            for keys, p, r in self._chunks(frontier, chunk):
                base = np.array([self.index[k] for k in keys])
                pair, succ, prob = self._outcomes(p)
                rewards.append((base, r))
                unique, inverse = np.unique(self._rows(succ), return_inverse=True)
                ids = np.empty(len(unique), dtype=index_type)
                for i, k in enumerate(unique.tolist()):
                    j = self.index.get(k)
                    if j is None:
                        j = self.index[k] = len(self.index)
                        found.append(k)
                    ids[i] = j
                if max_states is not None and len(self.index) > max_states:
                    raise TooLarge(f"{mdp.name}: more than {max_states} reachable states")
                transitions += len(pair)
                if transitions > max_transitions:
                    raise TooLarge(f"{mdp.name}: more than {max_transitions} transitions")
                if max_cpu is not None and time.process_time() - begin > max_cpu:
                    raise TooLarge(f"{mdp.name}: {len(self.index)} reachable states found in {max_cpu:g} CPU s "
                                   "and the search is not done")
                rows.append((base[pair // n_a] * n_a + pair % n_a).astype(index_type))
                cols.append(ids[inverse.ravel()])
                probs.append(prob)
            frontier = found
        s = len(self.index)
        coo = sp.coo_matrix((np.concatenate(probs), (np.concatenate(rows), np.concatenate(cols))), shape=(s * n_a, s))
        del probs, rows, cols
        t = coo.tocsr()
        del coo
        reward = np.zeros((s, n_a))
        for base, r in rewards:
            reward[base] = r
        self.V = np.zeros((mdp.horizon + 1, s))
        for k in range(1, mdp.horizon + 1):
            self.V[k] = (reward + (t @ self.V[k - 1]).reshape(s, n_a)).max(axis=1)

    @property
    def states(self) -> int:
        """How many states the optimum is over (the reachable ones)."""
        return len(self.index)

    @property
    def value0(self) -> float:
        """V*_H of the initial state."""
        return float(self.V[-1][0])

    def _pack(self, states: np.ndarray) -> np.ndarray:
        """The keys (B, W) int64 of ``states`` (B, n)."""
        words = np.zeros((len(states), self.n_words), dtype=np.int64)
        for w in range(self.n_words):
            on = self.word == w
            words[:, w] = (states[:, on].astype(np.int64) * self.weights[on]).sum(axis=1)
        return words

    def _rows(self, words: np.ndarray) -> np.ndarray:
        """The keys (B,) of the rows of ``words`` (B, W) as one void scalar each (``tolist`` gives their bytes)."""
        return np.ascontiguousarray(words).view(np.dtype((np.void, 8 * self.n_words))).ravel()

    def _keys(self, words: np.ndarray) -> list[bytes]:
        return self._rows(words).tolist()

    def _unpack(self, keys: list[bytes]) -> np.ndarray:
        """The states (B, n) of ``keys``."""
        words = np.frombuffer(b"".join(keys), dtype=np.int64).reshape(len(keys), self.n_words)
        return ((words[:, self.word] >> (np.arange(self.mdp.n_states) % _WORD)) & 1).astype(self.det.dtype)

    def _chunks(self, frontier: list[bytes], chunk: int) -> Iterator[tuple[list[bytes], np.ndarray, np.ndarray]]:
        """``frontier`` in pieces of at most ``chunk`` states whose outcomes stay within ``max_outcomes``, each with
        its ``_p_one``."""
        limit = self.max_states if self.max_states is not None else 2 ** 61
        pending = [frontier[i:i + chunk] for i in range(0, len(frontier), chunk)]
        while pending:
            keys = pending.pop()
            p, r = self._p_one(self._unpack(keys))
            splits = ((p > _EPS) & (p < 1 - _EPS)).sum(axis=2)                 # (B, N_a)
            most = int(splits.max())
            if most > 61 or 2 ** most > limit:
                raise TooLarge(f"{self.mdp.name}: one state-action pair has 2^{most} outcomes")
            if len(keys) > 1 and float(np.exp2(splits).sum()) > self.max_outcomes:
                pending += [keys[:len(keys) // 2], keys[len(keys) // 2:]]
            else:
                yield keys, p, r

    def _p_one(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P(x'_j = 1) (B, N_a, n) and the rewards (B, N_a) of ``states`` (B, n) under every action."""
        e = self.det.expand(states)
        p = np.empty((len(states), self.mdp.n_actions, self.mdp.n_states))
        p[:, :, self.det.dependent] = self.p_one[e.rows].transpose(0, 2, 1)
        p[:, :, self.det.independent] = self.p_one[e.fixed][:, None, :]
        return p, e.rewards

    def _outcomes(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every outcome of every (state, action) pair of ``p`` (B, N_a, n): its pair (flat index) (X,), successor
        key words (X, W) and probability (X,)."""
        flat = p.reshape(-1, p.shape[-1])
        pair = np.arange(len(flat))
        key = np.zeros((len(flat), self.n_words), dtype=np.int64)
        prob = np.ones(len(flat))
        for j in range(flat.shape[1]):
            q = flat[pair, j]
            split = (q > _EPS) & (q < 1 - _EPS)
            key[:, self.word[j]] += np.where(q >= 1 - _EPS, self.weights[j], 0)
            f = np.flatnonzero(split)
            pair = np.concatenate([pair, pair[f]])
            prob = np.concatenate([np.where(split, prob * (1 - q), prob), prob[f] * q[f]])
            grown = key[f].copy()
            grown[:, self.word[j]] += self.weights[j]
            key = np.concatenate([key, grown])
        return pair, key, prob

    def q(self, state: np.ndarray, steps: int) -> np.ndarray:
        """Q*_steps(s, .) (N_a,) of one state (n,) by one backup over V*_{steps - 1}."""
        p, r = self._p_one(np.asarray(state, dtype=self.det.dtype)[None])
        pair, succ, prob = self._outcomes(p)
        future = np.zeros(self.mdp.n_actions)
        np.add.at(future, pair, prob * self.V[steps - 1][[self.index[k] for k in self._keys(succ)]])
        return r[0] + future


class InvariantOptimum:
    """The exact agent's optimum over the invariant-respecting states, with ``ReachableOptimum``'s ``q`` and
    ``value0`` (V*_H of the initial state); ``states`` counts the states it is over."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        self.solver: ExactSolver = solver_for(mdp)
        self.states = self.solver.space.size
        self.value0 = optimal_value(mdp, mdp.init_state, mdp.horizon)

    def q(self, state: np.ndarray, steps: int) -> np.ndarray:
        """Q*_steps(s, .) (N_a,) of one state (n,)."""
        return self.solver.q_values(np.asarray(state), steps)


def _episodes(spec: str, instance: str) -> dict[int, tuple[int, float, list[StepRecord]]]:
    """``DB:RUN_ID`` -> {episode index: (seed, return, its steps)} of the run's finished episodes of ``instance``."""
    db, run = spec.rsplit(":", 1)
    with Store(db, create=False, readonly=True) as store:
        return {e.index: (e.seed, float(e.total), store.steps(e.id))
                for e in store.episodes(int(run), instance, status="ok") if e.total is not None}


def play_exact(opt: ReachableOptimum | InvariantOptimum, seed: int) -> float:
    """The return of one episode (simulator seed ``seed``) of the exact policy: each step's action of largest Q*."""
    mdp = opt.mdp
    sim = Simulator(mdp, seed)
    state, total = sim.reset(), 0.0
    for t in range(mdp.horizon):
        state, reward = sim.step(state, int(np.argmax(opt.q(state, mdp.horizon - t))), t)
        total += reward
    return total


def _mean_se(x: np.ndarray) -> str:
    return f"{x.mean():+.3f} ± {x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float('nan'):.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="recon_inst_mdp__1")
    parser.add_argument("--run", action="append", default=[], metavar="DB:RUN_ID", help="a stored run (repeatable)")
    parser.add_argument("--space", choices=("reachable", "invariant"), default="reachable",
                        help="the states the optimum is computed over (invariant: the exact agent's, any domain)")
    parser.add_argument("--steps", type=int, default=15, help="steps of the per-step regret shown")
    parser.add_argument("--exact-play", action="store_true", help="the exact policy plays the first run's seeds")
    parser.add_argument("--simulate", type=int, default=0, metavar="N",
                        help="the exact policy plays N episodes (simulator seeds 0..N-1): mean ± SE against V*")
    args = parser.parse_args()
    started = time.process_time()
    mdp = catalog.load(args.instance)
    opt = InvariantOptimum(mdp) if args.space == "invariant" else ReachableOptimum(mdp)
    print(f"{args.instance}: {opt.states} {args.space} states, V*_{mdp.horizon}(s0) = {opt.value0:.4f} "
          f"({time.process_time() - started:.0f} CPU s)")
    if args.simulate:
        returns = np.array([play_exact(opt, seed) for seed in range(args.simulate)])
        se = returns.std(ddof=1) / np.sqrt(len(returns))
        print(f"exact policy, {args.simulate} episodes: {returns.mean():.4f} ± {se:.4f}, "
              f"{(returns.mean() - opt.value0) / se:+.2f} SE from V*")
    first: dict[int, float] | None = None
    first_spec = ""
    for spec in args.run:
        episodes = _episodes(spec, args.instance)
        if not episodes:
            print(f"{spec}: no finished episode on {args.instance}")
            continue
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
              f"{np.round(by_step[:args.steps] / len(episodes), 3).tolist()}")
        if first is None:
            first, first_spec = regret, spec
            if args.exact_play:
                played = [play_exact(opt, episodes[idx][0]) - episodes[idx][1] for idx in sorted(episodes)]
                print(f"  exact policy on its seeds, paired return difference {_mean_se(np.array(played))}")
        else:
            common = sorted(set(first) & set(regret))
            paired = _mean_se(np.array([regret[i] - first[i] for i in common])) if common else "no common episode"
            print(f"  paired regret against {first_spec}: {paired} ({len(common)} episodes)")


if __name__ == "__main__":
    main()
