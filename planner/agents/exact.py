"""Exact finite-horizon backward induction over the states that respect the MDP's invariants: the ground truth for
tests and the ceiling of the leaderboard, for instances with up to ``DEFAULT_MAX_STATES`` such states.

The states are a product of blocks (``planner.agents.exact_space``); a value table ``V_k`` (k = steps left) is a
dense vector over them. ``V_k(s) = max_a R(s, a) + E[V_{k-1}(s') | s, a]``, where the expectation is computed by
factored contraction, one next-state block at a time (``planner.agents.exact_factors``), for every state and
transition signature at once: memory and time grow with the number of states times a small frontier, never with
its square. Flat actions that no transition can tell apart share one signature, so the contraction is paid per
signature, and an action-independent block once. The max runs over the actions legal in each state
(``FactoredMDP.legal_mask`` of every state, (N_a, S)); a state where none is (a dead end of the domain, which
rddlsim would refuse to leave) keeps every action, so values stay finite. Probability mass that the dynamics put
outside the restricted set (an invariant the dynamics do not preserve) is an error.

Value tables are computed once per MDP, extended on demand, and shared by every agent and by ``optimal_value`` for
the same MDP object.

Intermediate variables (deterministic ones: a decomposed CPF) are evaluated for every enumerated state and transition
signature (the signatures tell the intermediates' action classes apart too); a block whose members read one gets a
factor over the whole current state (``planner.agents.exact_factors``), which composes to the undecomposed
P(s' | s, a). A stochastic intermediate (an RDDL interm-fluent) is refused: its draw is shared by the variables that
read it, which the independent next-state blocks cannot express.
"""

from __future__ import annotations

import weakref

import numpy as np

from planner.agents.base import SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.exact_factors import (
    MAX_ENTRIES,
    Workspace,
    block_factors,
    expected_values,
    plan,
    reward_table,
    signature_groups,
)
from planner.agents.exact_space import StateSpace
from planner.mdp import FactoredMDP

DEFAULT_MAX_STATES = 2**22


class ExactSolver:
    """Backward induction tables for one MDP: rewards (S, N_a), block factors, ``V_k`` (S,) per k.

    ``signature`` (N_a,) maps a flat action to its transition signature, ``representative`` (U,) one flat action
    per signature; ``max_entries`` bounds the largest intermediate tensor of a contraction (float64 entries; the
    signatures are split into groups to stay below it). The solver keeps no reference to the MDP, so the per-MDP
    cache below can drop it when the MDP is freed.
    """

    def __init__(self, mdp: FactoredMDP, max_states: int = DEFAULT_MAX_STATES, max_entries: int = MAX_ENTRIES) -> None:
        self.space = StateSpace(mdp, max_states)
        classes = [tr.action_class for tr in (*mdp.transitions, *mdp.intermediates)]
        signatures = np.stack(classes, axis=1) if classes else np.zeros((mdp.n_actions, 0), dtype=np.int32)
        _, self.representative, signature = np.unique(signatures, axis=0, return_index=True, return_inverse=True)
        self.signature = signature.reshape(-1)
        self.factors = block_factors(mdp, self.space, self.representative)
        self._rewards = reward_table(mdp, self.space)                                    # (N_a, S)
        self._legal: np.ndarray | None = None                                            # (N_a, S) bool
        if mdp.legality:
            legal = mdp.legal_mask(self.space.states)                                    # (S, N_a)
            legal[~legal.any(axis=1)] = True
            self._legal = np.ascontiguousarray(legal.T)
        n_sig, shape = len(self.representative), self.space.shape
        self.groups = signature_groups(self.factors, shape, n_sig, max_entries)
        self._state_plan = plan(tuple(f.at((0,) * len(shape)) for f in self.factors), shape, np.arange(n_sig))
        self._work = Workspace()
        self.values: list[np.ndarray] = [np.zeros(self.space.size)]

    @property
    def rewards(self) -> np.ndarray:
        """R(s, a) (S, N_a) (a transposed view)."""
        return self._rewards.T

    def expected_next_all(self, value: np.ndarray) -> np.ndarray:
        """E[value(s') | s, u] (U, S) for every state and transition signature."""
        out = np.empty((len(self.representative), self.space.size))
        for group, group_plan in self.groups:
            out[group] = expected_values(value, self.factors, self.space.shape, group, group_plan, self._work).T
        return out

    def expected_next(self, value: np.ndarray, states: np.ndarray) -> np.ndarray:
        """E[value(s') | s, u] (len(states), U) for the state indices ``states`` and every transition signature."""
        everyone = np.arange(len(self.representative))
        rows = []
        for index in np.asarray(states).tolist():
            values = tuple(int(v) for v in np.unravel_index(index, self.space.shape))
            fixed = tuple(f.at(values) for f in self.factors)
            rows.append(expected_values(value, fixed, self.space.shape, everyone, self._state_plan, self._work,
                                        every_state=False)[0])
        return np.array(rows).reshape(len(rows), len(everyone))

    def value_table(self, steps: int) -> np.ndarray:
        """V_steps (S,): the optimal expected sum of the next ``steps`` rewards (computed once, then cached)."""
        while len(self.values) <= steps:
            future = self.expected_next_all(self.values[-1])                             # (U, S)
            table = np.full(self.space.size, -np.inf)
            for a, u in enumerate(self.signature.tolist()):
                q = self._rewards[a] + future[u]
                np.maximum(table, q if self._legal is None else np.where(self._legal[a], q, -np.inf), out=table)
            table.setflags(write=False)
            self.values.append(table)
        return self.values[steps]

    def q_values(self, state: np.ndarray, steps: int) -> np.ndarray:
        """Q_steps(state, a) (N_a,) for every flat action (legal in ``state`` or not), ``steps >= 1``."""
        index = self.space.index(state)
        future = self.value_table(steps - 1)
        return self._rewards[:, index] + self.expected_next(future, np.array([index]))[0, self.signature]


_SOLVERS: dict[int, tuple[weakref.ref, int, ExactSolver]] = {}


def solver_for(mdp: FactoredMDP, max_states: int = DEFAULT_MAX_STATES) -> ExactSolver:
    """The cached solver of ``mdp`` (one per MDP object), built on first use."""
    key = id(mdp)
    cached = _SOLVERS.get(key)
    if cached is not None and cached[0]() is mdp:
        if cached[2].space.size > max_states:
            raise AgentError(f"exact: {mdp.name} has {cached[2].space.size} states, above max_states={max_states}")
        return cached[2]
    solver = ExactSolver(mdp, max_states)
    # mypy cannot infer a lambda with default arguments; they bind key and the dict's pop at definition time
    _SOLVERS[key] = (weakref.ref(mdp, lambda _ref, key=key, pop=_SOLVERS.pop: pop(key, None)),  # type: ignore[misc]
                     max_states, solver)
    return solver


def optimal_value(mdp: FactoredMDP, state: np.ndarray | list[int], steps: int,
                  max_states: int = DEFAULT_MAX_STATES) -> float:
    """The optimal expected sum of the next ``steps`` rewards from ``state`` (rddlsim semantics, no terminal value)."""
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    solver = solver_for(mdp, max_states)
    return float(solver.value_table(int(steps))[solver.space.index(mdp.check_state(state))])


class ExactAgent(Agent):
    """Plays argmax_a Q*_k(s, a) from the cached backward-induction tables (k = lookahead truncated to steps left)."""

    name = "exact"
    supports_intermediates = True
    options = (
        SEED_OPTION,
        Option("lookahead", int, 0, "decisions to plan for, truncated to the steps left; 0 = the whole remaining "
               "horizon", minimum=0),
        Option("max_states", int, DEFAULT_MAX_STATES, "refuse instances with more invariant-respecting states",
               minimum=1),
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        if self.config["lookahead"] == 0:
            self.config["lookahead"] = mdp.horizon
        self.solver = solver_for(mdp, self.config["max_states"])

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        q = self.solver.q_values(state, steps)
        action = self.break_tie(q)
        return Diagnostics(action=action, value=float(q[action]), iterations=steps, converged=True,
                           extra={"lookahead": steps, "states": self.solver.space.size})
