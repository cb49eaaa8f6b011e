"""The two reference baselines of IPPC: noop and uniform random over the legal flat actions."""

from __future__ import annotations

import numpy as np

from planner.agents.base import Agent, Diagnostics


class NoopAgent(Agent):
    """Plays flat action 0 (every action fluent at its default) where it is legal, else the first legal action
    (``FactoredMDP.default_action``)."""

    name = "noop"
    supports_intermediates = True

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        return Diagnostics(action=self.mdp.default_action(state))


class RandomAgent(Agent):
    """Plays a legal flat action drawn uniformly by the agent's own generator."""

    name = "random"
    supports_intermediates = True

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        if self.legal_now is None:
            return Diagnostics(action=int(self.rng.integers(self.mdp.n_actions)))
        return Diagnostics(action=int(self.rng.choice(np.flatnonzero(self.legal_now))))
