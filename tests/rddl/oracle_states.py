"""Probe (state, action) pairs for the oracle tests: reachable-ish states from random rollouts of our simulator,
uniformly random states that respect the model's invariants, and states with non-parents of one variable flipped.
"""

from __future__ import annotations

import numpy as np

from planner.mdp import FactoredMDP, Invariant
from planner.simulator import Simulator


def _redraw(inv: Invariant, state: np.ndarray, rng: np.random.Generator) -> None:
    """Re-draw the members of ``inv`` in place: one member true (exactly one), or none / one (at most one)."""
    members = np.array(inv.members)
    state[members] = 0
    if inv.kind == "exactly_one" or rng.random() >= 1.0 / (len(members) + 1):
        state[rng.choice(members)] = 1


def satisfies_invariants(mdp: FactoredMDP, state: np.ndarray) -> bool:
    for inv in mdp.invariants:
        total = int(state[list(inv.members)].sum())
        if total > 1 or (inv.kind == "exactly_one" and total != 1):
            return False
    return True


def uniform_states(mdp: FactoredMDP, count: int, rng: np.random.Generator) -> np.ndarray:
    """``(count, n)`` states: every variable uniform, then each invariant group re-drawn to hold."""
    out = np.empty((count, mdp.n_states), dtype=np.int64)
    for k in range(count):
        for _ in range(100):
            state = rng.integers(0, mdp.cardinality)
            for inv in mdp.invariants:
                _redraw(inv, state, rng)
            if satisfies_invariants(mdp, state):
                break
        else:
            raise AssertionError(f"{mdp.name}: could not draw a state satisfying overlapping invariants")
        out[k] = state
    return out


def rollout_states(mdp: FactoredMDP, count: int, rng: np.random.Generator) -> np.ndarray:
    """``(count, n)`` states visited by uniformly random legal actions from the initial state."""
    visited = []
    while len(visited) < 4 * count:
        sim = Simulator(mdp, int(rng.integers(2**31)))
        state = sim.reset()
        for t in range(mdp.horizon):
            visited.append(state)
            state, _ = sim.step(state, int(rng.integers(mdp.n_actions)), t)
    visited_arr = np.array(visited)
    return visited_arr[rng.choice(len(visited_arr), size=count, replace=False)]


def probe_pairs(mdp: FactoredMDP, n_rollout: int, n_uniform: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(states (P, n), actions (P,))`` with P = n_rollout + n_uniform; every legal action used about equally."""
    states = np.vstack([rollout_states(mdp, n_rollout, rng), uniform_states(mdp, n_uniform, rng)])
    actions = rng.permutation(np.resize(np.arange(mdp.n_actions), len(states)))
    return states, actions


def flip_non_parents(mdp: FactoredMDP, state: np.ndarray, var: int, rng: np.random.Generator) -> np.ndarray:
    """``state`` with each variable that is not a parent of ``var`` (directly or through intermediates) changed with
    probability 1/2.

    Invariant groups that contain a parent keep their original values; the others are re-drawn to hold.
    """
    parents = set(mdp.state_ancestors(mdp.transitions[var].parents))
    out = state.copy()
    free = np.array([j for j in range(mdp.n_states) if j not in parents], dtype=np.int64)
    change = free[rng.random(len(free)) < 0.5]
    shift = rng.integers(1, mdp.cardinality[change])
    out[change] = (out[change] + shift) % mdp.cardinality[change]
    for inv in mdp.invariants:
        if parents & set(inv.members):
            out[list(inv.members)] = state[list(inv.members)]
        else:
            _redraw(inv, out, rng)
    return out
