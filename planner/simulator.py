"""A seeded simulator with rddlsim semantics and common random numbers.

An episode has ``mdp.horizon`` decisions. At step ``t`` (0-based) the reward is ``R(s_t, a_t)``, evaluated on the
pre-transition state and the action; the return is the sum of the rewards (discount 1, as in IPPC 2011). Next-state
variables are sampled independently given ``(s_t, a_t)`` by inverse CDF from one uniform ``u[t, i]`` per variable,
whatever its cardinality (a k-valued variable takes the value v with ``cdf[v-1] <= u < cdf[v]``; a boolean is the case
k = 2, true when ``u >= P(false)``); the uniforms depend only on ``(seed, t, i)``, never on the actions, so every agent
faces the same randomness. Intermediate variables (``FactoredMDP.intermediates``) are evaluated on ``(s_t, a_t)`` in
index order first; a stochastic one draws from its own stream, uniform ``(seed, t, n + j)``, so the state's uniforms
(and every episode of an MDP without intermediates) are those of an MDP without them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from planner.errors import UsageError
from planner.mdp import FactoredMDP

if TYPE_CHECKING:
    from collections.abc import Callable


class ActingAgent(Protocol):
    """What ``run_episode`` needs of an agent (``planner.agents.base.Agent`` satisfies it)."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, state: np.ndarray, steps_left: int, deadline: float | None = None) -> int: ...


class Simulator:
    """Simulates one MDP with common random numbers keyed by ``(seed, t, variable)``."""

    def __init__(self, mdp: FactoredMDP, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
        self.mdp = mdp
        self.seed = int(seed)

    def reset(self) -> np.ndarray:
        """The initial state, an int array ``(n,)``."""
        return np.array(self.mdp.init_state, dtype=np.int64)

    def uniforms(self, t: int) -> np.ndarray:
        """The common random numbers of step ``t``: shape ``(n,)``, in [0, 1)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(t)]))
        return rng.random(self.mdp.n_states)

    def intermediate_uniforms(self, t: int) -> np.ndarray:
        """The uniforms of the intermediates at step ``t``: shape ``(m,)``, entry j from the stream
        ``(seed, t, n + j)`` (drawn only for the intermediates that are stochastic somewhere)."""
        mdp = self.mdp
        out = np.zeros(mdp.n_intermediates)
        for j, kind in enumerate(mdp.intermediate_kinds):
            if kind != "decomposition":
                out[j] = np.random.default_rng(np.random.SeedSequence([self.seed, int(t), mdp.n_states + j])).random()
        return out

    def step(self, state: np.ndarray, action_index: int, t: int) -> tuple[np.ndarray, float]:
        """Apply flat action ``action_index`` at step ``t``: returns ``(next_state (n,), R(state, action))``.

        Raises ``MDPError`` for an action index out of range or illegal in ``state`` (naming the action and the
        violated constraint) or a malformed state, ``UsageError`` for a step outside
        the horizon (both are ``ValueError``s).
        """
        mdp = self.mdp
        state = mdp.check_state(state)
        action = mdp.check_action(action_index, state)
        if not 0 <= int(t) < mdp.horizon:
            raise UsageError(f"step {t} is outside the horizon 0..{mdp.horizon - 1} of {mdp.name}")
        extended = mdp.evaluate_intermediates(state, action, self.intermediate_uniforms(t)) if mdp.intermediates \
            else state
        reward = mdp.reward(extended, action)
        u = self.uniforms(t)
        cdf = np.cumsum(mdp.next_distributions(extended, action), axis=1)
        nxt = np.minimum((u[:, None] >= cdf).sum(axis=1), mdp.cardinality - 1)
        return nxt.astype(np.int64), reward


@dataclass(frozen=True)
class Episode:
    """One simulated episode: ``states`` (H+1, n), ``actions`` (H,), ``rewards`` (H,), ``decision_seconds`` (H,)."""

    seed: int
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    decision_seconds: np.ndarray

    @property
    def total(self) -> float:
        return float(self.rewards.sum())


def run_episode(mdp: FactoredMDP, agent: ActingAgent, seed: int,
                clock: Callable[[], float] | None = None) -> Episode:
    """Play one full episode of ``mdp.horizon`` decisions with ``agent`` on simulator seed ``seed``.

    The agent is reset with the same seed, so an episode is a pure function of (mdp, agent options, seed).
    """
    import time

    now = clock or time.perf_counter
    sim = Simulator(mdp, seed)
    state = sim.reset()
    agent.reset(seed)
    states, actions, rewards, seconds = [state], [], [], []
    for t in range(mdp.horizon):
        start = now()
        action = agent.act(state, mdp.horizon - t)
        seconds.append(now() - start)
        state, reward = sim.step(state, action, t)
        states.append(state)
        actions.append(action)
        rewards.append(reward)
    return Episode(seed=int(seed), states=np.array(states), actions=np.array(actions, dtype=np.int64),
                   rewards=np.array(rewards, dtype=np.float64), decision_seconds=np.array(seconds))
