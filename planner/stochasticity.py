"""How stochastic an MDP's dynamics are: the paper's normalized entropy H_MDP.

    H_MDP = sum_{i, x_t, a_t} H(P(x^(i)_{t+1} | x_t, a_t)) / (N_e N_a N_s^{N_e} log N_s)  in [0, 1]

(0: deterministic, 1: every next value uniform), the mean over variables, full states and flat actions of each next
variable's entropy in units of its maximum. A variable's distribution depends on the state only through its
parents, and every parent configuration appears equally often among the full states, so the mean over full states is
the mean over parent configurations; with several cardinalities each variable is normalized by log of its own, and
flat actions enter through their action classes, weighted by the number of flat actions in each class.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import xlogy

from planner.mdp import FactoredMDP, Transition


def normalized_entropies(probs: np.ndarray) -> np.ndarray:
    """H(p) / log(card) of every distribution along the last axis of ``probs`` (..., card); shape (...)."""
    card = probs.shape[-1]
    return -xlogy(probs, probs).sum(axis=-1) / np.log(card)


def transition_entropy(transition: Transition) -> float:
    """The mean normalized entropy of one CPT over its parent configurations and the flat actions."""
    per_class = normalized_entropies(transition.table)                      # parents + (n_classes,)
    weights = np.bincount(transition.action_class, minlength=transition.n_classes) / transition.action_class.size
    return float((per_class.reshape(-1, transition.n_classes) @ weights).mean())


def normalized_entropy(mdp: FactoredMDP, variables: Sequence[int] | None = None) -> float:
    """H_MDP of ``mdp`` over ``variables`` (default: every state variable)."""
    chosen = range(mdp.n_states) if variables is None else variables
    values = [transition_entropy(mdp.transitions[i]) for i in chosen]
    if not values:
        raise ValueError(f"{mdp.name}: no state variables to average the entropy over")
    return float(np.mean(values))
