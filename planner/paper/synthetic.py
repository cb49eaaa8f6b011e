"""The synthetic factored MDPs of the paper's Figure 2 (appendix "Synthetic MDPs"), seeded.

``N_e`` binary entities on a ring, entity ``i`` with the two parent entities ``(i, i+1 mod N_e)``, binary actions,
``T`` time steps (states x_1 .. x_T, actions a_1 .. a_{T-1}), and one all-or-nothing reward: entity 0 (the paper's
"entity 1") in state 0 at step T. The dynamics are ``P(x'_i | x_pa, a) = Pbar^s / Z`` with ``Pbar ~ U[0, 1]`` drawn
per (entity, parent values, action, next value), one exponent ``s`` for the whole MDP and ``Z`` normalizing every
distribution (probabilities below ``NEGLIGIBLE`` set to 0); ``s`` is solved by bisection so that the normalized
entropy H_MDP (``planner.stochasticity``) is the requested one (``s = 0``: uniform, H = 1; ``s -> infinity``: each
distribution a point mass on its largest Pbar, H = 0). The initial state is drawn uniformly. The paper leaves ``N_e``
open; 4 is the default here.

``to_factored`` gives the same MDP as a ``FactoredMDP`` for the planners, with rddlsim's stationary rewards: a
deterministic clock variable (values 0 .. T-1) and a reward term R(x_0, clock) = 1 if x_0 = 0 and clock = T-1, over
``T`` decisions (the last decision's reward is the reward of x_T; its action changes nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.mdp import FactoredMDP
from planner.paper.tables import build_mdp
from planner.stochasticity import normalized_entropies

# Probabilities below this are set to 0 (the others renormalized): they are below double precision next to 1, and
# GLOP declares the VI LP infeasible when a CPT holds one (e.g. 2.6e-16 at H_MDP = 0.26).
NEGLIGIBLE = 1e-15
MAX_JOINT_STATES = 2**10
MAX_SEQUENCES = 2**12
_BISECTION_STEPS = 200


@dataclass(frozen=True)
class SyntheticMDP:
    """``tables`` (N_e, 2, 2, N_a, 2): P(x'_i = v | x_i, x_{i+1}, a); ``init_state`` (N_e,); ``horizon`` T (states);
    ``exponent`` s; ``entropy`` the achieved H_MDP (the requested one up to the bisection tolerance)."""

    tables: np.ndarray
    init_state: np.ndarray
    horizon: int
    exponent: float
    entropy: float

    @property
    def n_entities(self) -> int:
        return int(self.tables.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.tables.shape[3])

    def parents(self, i: int) -> tuple[int, int]:
        return i, (i + 1) % self.n_entities

    def joint(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The flat model: ``P`` (N_a, S, S) over the 2^N_e joint states (entity 0 the most significant bit), the goal
        mask (S,) (entity 0 at 0) and the index of the initial state."""
        n = self.n_entities
        states = (np.arange(2**n)[:, None] >> (n - 1 - np.arange(n))[None, :]) & 1       # (S, N_e)
        P = np.ones((self.n_actions, 2**n, 2**n))
        for i in range(n):
            a_par, b_par = self.parents(i)
            probs = self.tables[i][states[:, a_par], states[:, b_par]]                  # (S, N_a, 2)
            P *= probs.transpose(1, 0, 2)[:, :, states[:, i]]
        start = int((self.init_state * (1 << (n - 1 - np.arange(n)))).sum())
        return P, states[:, 0] == 0, start

    def to_factored(self, name: str = "synthetic") -> FactoredMDP:
        """The MDP with a clock, over ``horizon`` decisions (see the module docstring)."""
        n, T, n_a = self.n_entities, self.horizon, self.n_actions
        cards = [2] * n + [T]
        parents = [self.parents(i) for i in range(n)] + [(n,)]
        clock = np.zeros((T, n_a, T))
        clock[np.arange(T), :, np.minimum(np.arange(T) + 1, T - 1)] = 1.0
        reward = np.zeros((2, T, n_a))
        reward[0, T - 1, :] = 1.0
        return build_mdp(name, cards, parents, list(self.tables) + [clock], [((0, n), reward)], n_a,
                         list(self.init_state) + [0], T)


def _tempered(base: np.ndarray, exponent: float) -> np.ndarray:
    """``base ** exponent`` normalized along the last axis, in log space (no underflow); ``inf``: the argmax."""
    if np.isinf(exponent):
        return np.eye(base.shape[-1])[np.argmax(base, axis=-1)]
    logits = exponent * np.log(base)
    logits -= logits.max(axis=-1, keepdims=True)
    probs = np.exp(logits)
    probs /= probs.sum(axis=-1, keepdims=True)
    probs[probs < NEGLIGIBLE] = 0.0
    return probs / probs.sum(axis=-1, keepdims=True)


def check_size(entities: int, horizon: int, n_actions: int) -> None:
    """Refuse a generator size whose exact inference types cannot be enumerated (``ValueError`` names the limit)."""
    if entities < 2:
        raise ValueError(f"synthetic: {entities} entities; each entity needs two parent entities, so at least 2")
    if horizon < 2:
        raise ValueError(f"synthetic: horizon {horizon}; at least 2 time steps (one action)")
    if n_actions < 2:
        raise ValueError(f"synthetic: {n_actions} actions; at least 2")
    if 2**entities > MAX_JOINT_STATES:
        raise ValueError(f"synthetic: {entities} entities give 2^{entities} = {2**entities} joint states, too many to "
                         f"enumerate (at most {MAX_JOINT_STATES})")
    if n_actions ** (horizon - 1) > MAX_SEQUENCES:
        raise ValueError(f"synthetic: {n_actions}^{horizon - 1} = {n_actions ** (horizon - 1)} action sequences, too "
                         f"many to enumerate (at most {MAX_SEQUENCES})")


def generate(rng: np.random.Generator, entropy: float, entities: int = 4, horizon: int = 4,
             n_actions: int = 2) -> SyntheticMDP:
    """One synthetic MDP with normalized entropy ``entropy`` in [0, 1]."""
    if not 0.0 <= float(entropy) <= 1.0 or not np.isfinite(entropy):
        raise ValueError(f"synthetic: the normalized entropy must be in [0, 1], got {entropy!r}")
    check_size(entities, horizon, n_actions)
    base = rng.uniform(size=(entities, 2, 2, n_actions, 2))
    base = np.maximum(base, np.finfo(float).tiny)
    init = rng.integers(2, size=entities)
    if entropy >= 1.0:
        exponent = 0.0
    elif entropy <= 0.0:
        exponent = np.inf
    else:
        lo, hi = -30.0, 30.0                                   # log of the exponent
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            if normalized_entropies(_tempered(base, np.exp(mid))).mean() > entropy:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-12:
                break
        exponent = float(np.exp(0.5 * (lo + hi)))
    tables = _tempered(base, exponent)
    return SyntheticMDP(tables, init, horizon, exponent, float(normalized_entropies(tables).mean()))
