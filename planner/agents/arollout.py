"""ARollout (Cui et al. 2015): score every first action by one product-approximation forward pass.

For each first action a, the K-step objective sum_{t<K} E[R(s_t, a_t)] is computed with independent per-variable
marginals (``planner.agents.marginals``), playing a at step 0 and the uniform random policy over the legal flat
actions afterwards (each factor's action-class distribution is the fraction of flat actions in each class). All
first actions are one batch, so a decision is a few numpy calls per lookahead step and factor group. With a leaf
(option ``leaf``, ``planner.agents.leaf``) the expected leaf value of the steps after the window is added at its last
decision.
"""

from __future__ import annotations

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, AgentError, Diagnostics
from planner.agents.leaf import LEAF_OPTION, leaf_for
from planner.agents.marginals import ForwardModel
from planner.mdp import FactoredMDP


class ARolloutAgent(Agent):
    """Argmax over first actions of the product-approximation value of "a, then uniformly random"."""

    name = "arollout"
    supports_intermediates = True  # the forward marginals propagate them (no leaf on such an MDP)
    options = (SEED_OPTION, LOOKAHEAD_OPTION, LEAF_OPTION)

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        self.model = ForwardModel(mdp)
        if mdp.intermediates and self.config["leaf"] != "none":
            raise AgentError(f"{self.name}: leaf={self.config['leaf']} does not support intermediate variables")
        self.leaf = leaf_for(self.config["leaf"], mdp)
        self._first = np.eye(mdp.n_actions)

    def scores(self, state: np.ndarray, steps: int, steps_after: int = 0) -> np.ndarray:
        """The value estimate (N_a,) of every first action over ``steps`` decisions from ``state`` (n,), plus the
        leaf value of the ``steps_after`` steps after them (if the agent has a leaf)."""
        uniform = self.model.uniform_policy()
        final = self.model.final_groups(self.leaf.final_rewards(steps_after)) if self.leaf and steps_after else None
        return self.model.rollout(self.model.point_marginals(state), [self._first] + [uniform] * (steps - 1), final)

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        scores = self.scores(state, steps, steps_left - steps)
        action = self.break_tie(scores)
        return Diagnostics(action=action, value=float(scores[action]), iterations=1, converged=True,
                           extra={"lookahead": steps})
