"""pyRDDLGym's ordinary lifted simulator as an oracle for instances with enum-valued state fluents (tests only).

The batched oracle (``oracle_pyrddlgym``) takes boolean fluents only; this one runs ``RDDLSimulator.step`` once per
sample, so it is slow but takes everything pyRDDLGym simulates (``Discrete``, ``switch``, enum comparisons).
States are our vectors of value indices: pyRDDLGym stores an enum-valued fluent as the index of its value in the
type's declaration order (the same index as ours) and observes it as the value's name without ``@`` ('east');
grounded names and enum arguments are mapped by ``planner.rddl.naming``. pyRDDLGym evaluates the reward after the
CPFs, which is R(s_t, a_t) for domains whose reward reads no next-state fluent (true of every domain checked here).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from pyRDDLGym.core.compiler.model import RDDLLiftedModel, RDDLPlanningModel
from pyRDDLGym.core.simulator import RDDLSimulator

from planner.mdp import FactoredMDP
from planner.rddl.naming import pyrddlgym_name, pyrddlgym_value
from tests.rddl.oracle_pyrddlgym import _parse
from tests.rddl.oracle_stats import Comparison, compare


class LiftedOracle:
    """pyRDDLGym's simulator of one instance, addressed in our state names, value indices and flat actions."""

    def __init__(self, domain_path: str | Path, instance_path: str | Path, mdp: FactoredMDP, seed: int = 7) -> None:
        self.mdp = mdp
        self.model = RDDLLiftedModel(_parse(Path(domain_path), Path(instance_path)))
        self.sim = RDDLSimulator(self.model, rng=np.random.default_rng(seed))
        self.sim.reset()
        self.keys = [pyrddlgym_name(n) for n in mdp.state_names]
        names = mdp.value_names or ((),) * mdp.n_states
        self.index = [{pyrddlgym_value(v): k for k, v in enumerate(values)} for values in names]

    def observe(self, obs: dict) -> np.ndarray:
        """Our state vector ``(n,)`` of a pyRDDLGym observation."""
        return np.array([index[str(obs[key])] if index else int(obs[key])
                         for key, index in zip(self.keys, self.index, strict=True)])

    def _load(self, state: np.ndarray) -> None:
        """Set the simulator's state fluents to our state vector ``(n,)``."""
        sim = self.sim
        sim.subs = dict(sim.init_values)
        for key, value in zip(self.keys, state.tolist(), strict=True):
            var, objects = RDDLPlanningModel.parse_grounded(key)
            if objects:
                tensor = np.array(sim.subs[var], copy=True)
                tensor[self.model.object_indices(objects)] = value
                sim.subs[var] = tensor
            else:
                sim.subs[var] = np.asarray(value, dtype=np.asarray(sim.subs[var]).dtype)

    def step(self, state: np.ndarray, action: int) -> tuple[np.ndarray, float]:
        """One sampled next state ``(n,)`` and the reward from ``state`` under our flat ``action``."""
        self._load(state)
        true = {pyrddlgym_name(f): True
                for f, on in zip(self.mdp.action_fluents, self.mdp.actions[action], strict=True) if on}
        obs, reward, _ = self.sim.step(self.sim.prepare_actions_for_sim(true))
        return self.observe(obs), float(reward)

    def legal(self, state: np.ndarray, action: np.ndarray) -> bool:
        """Whether pyRDDLGym's action preconditions accept the joint ``action`` (bool, in our action-fluent order)
        in ``state`` (n,)."""
        self._load(state)
        true = {pyrddlgym_name(f): True for f, on in zip(self.mdp.action_fluents, action, strict=True) if on}
        return bool(self.sim.check_action_preconditions(self.sim.prepare_actions_for_sim(true), silent=True))


def check_legality(mdp: FactoredMDP, oracle: LiftedOracle, state: np.ndarray, rng: np.random.Generator,
                   n_candidates: int, n_others: int) -> tuple[np.ndarray, int, int]:
    """Our legality in ``state`` (n,) against pyRDDLGym's preconditions: ``n_candidates`` random candidate rows must
    agree, and of ``n_others`` random joint actions of 1-3 true fluents every one that is not a candidate must be
    illegal there. Returns our legal mask (N_a,), the number of candidates found legal and of non-candidates
    checked."""
    rows = {row.tobytes() for row in mdp.actions}
    n_fluents = len(mdp.action_fluents)
    mask = mdp.legal_mask(state)
    legal = illegal = 0
    for k in rng.choice(mdp.n_actions, size=min(n_candidates, mdp.n_actions), replace=False).tolist():
        assert bool(mask[k]) == oracle.legal(state, mdp.actions[k]), (state.tolist(), mdp.action_name(k))
        legal += int(mask[k])
    for _ in range(n_others):  # most of them are not candidates
        action = np.zeros(n_fluents, dtype=bool)
        action[rng.choice(n_fluents, size=int(rng.integers(1, min(4, n_fluents + 1))), replace=False)] = True
        if action.tobytes() not in rows:
            assert not oracle.legal(state, action), (state.tolist(), np.flatnonzero(action).tolist())
            illegal += 1
    return mask, legal, illegal


def random_states(mdp: FactoredMDP, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``count`` states ``(n,)`` drawn uniformly over every variable's values (the initial state first)."""
    return [mdp.init_state.copy()] + [rng.integers(0, mdp.cardinality) for _ in range(count - 1)]


def intermediate_outcomes(mdp: FactoredMDP, state: np.ndarray, action: int) -> list[tuple[np.ndarray, float]]:
    """Every extended state ``(n + m,)`` that (``state`` (n,), flat ``action``) can give, with its probability: the
    values of the stochastic intermediates enumerated in index order (one outcome without stochastic ones)."""
    n = mdp.n_states
    outcomes = [(np.concatenate([np.asarray(state, dtype=np.int64), np.zeros(mdp.n_intermediates, dtype=np.int64)]),
                 1.0)]
    for j, tr in enumerate(mdp.intermediates):
        grown = []
        for extended, prob in outcomes:
            row = tr.table[tuple(int(extended[p]) for p in tr.parents) + (int(tr.action_class[action]),)]
            for value in np.flatnonzero(row > 0.0).tolist():
                out = extended.copy()
                out[n + j] = value
                grown.append((out, prob * float(row[value])))
        outcomes = grown
    return outcomes


def check_against_pyrddlgym(mdp: FactoredMDP, oracle: LiftedOracle, states: list[np.ndarray], actions: list[int],
                            n_samples: int) -> Comparison:
    """Sample ``n_samples`` next states of every (state, action) pair from pyRDDLGym and compare each variable's
    value counts with ``mdp.next_distributions`` (binomial tests), averaged over the intermediates' outcomes
    (``intermediate_outcomes``); every sampled next state must have a positive probability under the compiled model
    (which checks that variables that share an intermediate move together), and the reward must equal ``mdp.reward``
    of one outcome exactly (of every outcome when they agree)."""
    width = int(mdp.cardinality.max())
    valid = np.arange(width)[None, :] < mdp.cardinality[:, None]
    rows = np.arange(mdp.n_states)
    counts, probs = [], []
    for state, action in itertools.product(states, actions):
        count = np.zeros((mdp.n_states, width), dtype=np.int64)
        outcomes = intermediate_outcomes(mdp, state, action)
        dists = [mdp.next_distributions(ext if mdp.intermediates else state, action) for ext, _ in outcomes]
        rewards = {mdp.reward(ext if mdp.intermediates else state, action) for ext, _ in outcomes}
        for _ in range(n_samples):
            nxt, reward = oracle.step(state, action)
            count[rows, nxt] += 1
            if not any(np.isclose(reward, r, rtol=1e-9, atol=1e-9) for r in rewards):
                raise AssertionError(f"reward {reward} from pyRDDLGym, {sorted(rewards)} compiled, at state "
                                     f"{state.tolist()} under {mdp.action_name(action)}")
            if not any(np.all(d[rows, nxt] > 0.0) for d in dists):
                raise AssertionError(f"next state {nxt.tolist()} from pyRDDLGym has probability 0 compiled, at state "
                                     f"{state.tolist()} under {mdp.action_name(action)}")
        counts.append(count)
        probs.append(sum(p * d for (_, p), d in zip(outcomes, dists, strict=True)))
    mask = np.broadcast_to(valid, (len(counts), *valid.shape))
    return compare(np.array(counts), n_samples, np.array(probs), mask=mask)
