"""Our planners as a pyRDDLGym agent: ``PlannerAgent(domain_file, instance_file, agent="vbp", **options)`` is a
``pyRDDLGym.core.policy.BaseAgent``, for ``agent.evaluate(env, ...)`` and for a user's own loop::

    env = pyRDDLGym.make(domain_file, instance_file)
    agent = PlannerAgent(domain_file, instance_file, agent="vbp", lookahead=4)
    state, _ = env.reset(seed=0)
    agent.reset()
    for _ in range(env.horizon):
        state, reward, terminated, truncated, _ = env.step(agent.sample_action(state))

The instance is compiled with our front end (``planner.rddl.compile_files``); states and actions cross with
pyRDDLGym's grounded names (``running___c1``), mapped by ``planner.rddl.naming``; an enum-valued state fluent's
observed value is pyRDDLGym's name of the enum value (``'high'`` for ``@high``). The agent counts the steps left
itself: ``reset()`` starts an episode of ``horizon`` decisions and every ``sample_action`` uses one (a loop that never
calls ``reset`` gets one at its first decision). Episode ``k`` since construction plans with seed ``seed + k``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pyRDDLGym.core.policy import BaseAgent

from planner.agents import build_agent
from planner.errors import UsageError
from planner.rddl import compile_files
from planner.rddl.naming import from_pyrddlgym_name, pyrddlgym_name, pyrddlgym_value


class PlannerAgent(BaseAgent):
    """One of our agents (``ippc agents`` lists them) deciding pyRDDLGym steps; ``options`` are the agent's."""

    use_tensor_obs = False  # pyRDDLGym's dict observations (grounded names -> values)

    def __init__(self, domain_file: str | Path, instance_file: str | Path, agent: str = "vbp", seed: int = 0,
                 **options: Any) -> None:
        self.mdp = compile_files(domain_file, instance_file)
        self.agent = build_agent(agent, self.mdp, **options)
        self.seed = int(seed)
        self.episodes = 0
        self.steps_left = 0  # 0: the next decision starts an episode
        self._state_keys = [pyrddlgym_name(n) for n in self.mdp.state_names]
        self._action_keys = [pyrddlgym_name(n) for n in self.mdp.action_fluents]
        self._value_index = [{pyrddlgym_value(v): k for k, v in enumerate(names)}
                             for names in (self.mdp.value_names or [()] * self.mdp.n_states)]

    def reset(self) -> None:
        """Start an episode: ``horizon`` decisions left, the agent re-seeded with ``seed + episode``."""
        self.agent.reset(self.seed + self.episodes)
        self.episodes += 1
        self.steps_left = self.mdp.horizon

    def state_vector(self, state: Mapping[str, Any]) -> np.ndarray:
        """pyRDDLGym's observation ``{running___c1: True, facing: 'east', ...}`` as our state vector (n_states,)
        int."""
        missing = [k for k in self._state_keys if k not in state]
        if missing:
            raise UsageError(f"the observation lacks state fluent {from_pyrddlgym_name(missing[0])} ({missing[0]}); "
                             f"is the environment built from the same instance ({self.mdp.name})?")
        values = []
        for key, index in zip(self._state_keys, self._value_index, strict=True):
            value = state[key]
            if index:
                if str(value) not in index:
                    raise UsageError(f"the observation gives {key} the value {value!r}, which is not one of "
                                     f"{', '.join(index)}")
                values.append(index[str(value)])
            else:
                values.append(int(value))
        return np.array(values, dtype=np.int64)

    def action_dict(self, action: int) -> dict[str, bool]:
        """Flat action ``action`` as pyRDDLGym's action dict: the true fluents only (the rest take their default)."""
        row = self.mdp.actions[action]
        return {self._action_keys[f]: True for f in np.flatnonzero(row)}

    def sample_action(self, state: Any) -> dict[str, bool]:
        """The agent's decision for ``state`` with the steps left of this episode."""
        if self.steps_left < 1:
            self.reset()
        action = self.agent.act(self.state_vector(state), self.steps_left)
        self.steps_left -= 1
        return self.action_dict(action)
