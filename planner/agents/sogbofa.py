"""SOGBOFA-style conformant planner (Cui and Khardon): gradient ascent on open-loop action marginals.

The plan is one distribution ``pi_t`` over the legal flat actions per lookahead step (an open-loop, "conformant"
policy); its value is the product-approximation objective sum_{t<K} E[R(s_t, a_t)] of ``planner.agents.marginals``,
and its exact gradient comes from the hand-written reverse pass there. This approximates marginal-MAP inference
(the paper's F~^MMAP_{lambda=0}).

Why the flat-action simplex and not per-fluent Bernoulli marginals (the original SOGBOFA's parametrization with a
projection onto the legal set): the legal flat actions of our instances are enumerated (at most a few dozen), so a
distribution over them represents exactly the legal open-loop randomizations — concurrency limits and
state-action constraints included — with no projection heuristics, and the reverse pass pays per action class.

Optimization, per decision and batched over restarts (axis B): projected gradient ascent. The gradient is made
tangent to the simplex (its mean over actions removed, so adding a constant to every reward changes nothing), scaled
so that its largest entry moves a probability by the restart's step size, and projected back onto the simplex; a
step that does not improve the objective is undone and the step size halved (it grows by 1.25 after an accepted
step). A restart stops when its step size falls below ``_MIN_STEP``, its gradient vanishes, or its objective gained
less than ``_STALL_TOL`` (relative) over the last ``_WINDOW`` updates; the decision stops when every restart stopped,
after ``updates`` updates, or at the deadline. Restart 0 is the previous decision's plan shifted by one step (warm
start), then the uniform plan, then random Dirichlet plans from the agent's generator.

Read-out. Every restart's plan is rounded (the most probable action of every step); these plans and the N_a constant
plans ("always a") seed a discrete polish: coordinate ascent that tries every flat action at one step of every seed
in one batched pass and keeps the best (full sweeps when the work ``B * N_a * K^2 * table entries`` fits
``_POLISH_BUDGET``, otherwise only the best seed and only its first step); both the rounding and the polish take the
lowest index among entries within ``_SCORE_TOL`` of the maximum, so float rounding never decides between actions that
tie in exact arithmetic (symmetric actions). The played action is the first action of the best polished plan
(ties between first actions broken by the agent's generator) and ``value`` is that plan's score. Plans are compared
after rounding because the relaxed objective of a mixed plan is biased upward by the product approximation (two
variables driven by the same random action are treated as independent): on the paper's reactivity-avoidance MDP a
mixed plan scores above every deterministic one. A deterministic plan of a deterministic MDP is scored exactly.
The gradient ascent is a local method: on small random deterministic MDPs it misses the optimal open-loop plan on a
few percent of states, which the constant seeds and the polish reduce but do not remove (see the tests).

With a leaf (option ``leaf``, ``planner.agents.leaf``) the objective adds the expected leaf value of the steps after
the window at its last decision, in the optimization, the seeds' scores and the polish alike.
"""

from __future__ import annotations

import time

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.leaf import LEAF_OPTION, leaf_for
from planner.agents.marginals import ForwardModel, project_simplex
from planner.mdp import FactoredMDP

_MIN_STEP = 1e-3
_GROW, _SHRINK, _MAX_STEP = 1.25, 0.5, 1.0
_FLAT_GRAD = 1e-10
_SCORE_TOL = 1e-9
_MAX_SWEEPS = 5
_WINDOW, _STALL_TOL = 10, 1e-3
_POLISH_BUDGET = 1e8


def _first_best(x: np.ndarray, axis: int) -> np.ndarray:
    """The first index along ``axis`` whose entry is within ``_SCORE_TOL`` (relative) of the maximum: an argmax that
    rounding cannot flip between entries that are equal in exact arithmetic (symmetric actions)."""
    top = x.max(axis=axis, keepdims=True)
    return np.argmax(x >= top - _SCORE_TOL * np.maximum(1.0, np.abs(top)), axis=axis)


class SogbofaAgent(Agent):
    """Conformant gradient planner over per-step flat-action distributions."""

    name = "sogbofa"
    supports_intermediates = True  # the forward marginals propagate them (no leaf on such an MDP)
    options = (
        SEED_OPTION,
        LOOKAHEAD_OPTION,
        Option("updates", int, 500, "maximum gradient updates per decision", minimum=1),
        Option("step_size", float, 0.5, "initial step: the largest probability change of one update", minimum=1e-6,
               maximum=1.0),
        Option("restarts", int, 3, "plans optimized in parallel (warm start, uniform, then random)", minimum=1),
        Option("warm_start", bool, True, "start one restart from the previous decision's plan, shifted"),
        LEAF_OPTION,
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        self.model = ForwardModel(mdp)
        if mdp.intermediates and self.config["leaf"] != "none":
            raise AgentError(f"{self.name}: leaf={self.config['leaf']} does not support intermediate variables")
        self.leaf = leaf_for(self.config["leaf"], mdp)
        self._final: list | None = None       # the leaf's final reward groups of the current decision
        self._entries = (mdp.cpt_entries + sum(int(term.table.size) for term in mdp.rewards)
                         + sum(int(tr.table.size) for tr in mdp.intermediates))
        self._previous: np.ndarray | None = None

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._previous = None

    def _initial_plans(self, steps: int) -> np.ndarray:
        """(K, R, N_a): the previous decision's plan shifted by one step (warm start, if any), the uniform plan, then
        Dirichlet(1) plans from the agent's generator."""
        n_a, restarts = self.mdp.n_actions, int(self.config["restarts"])
        uniform = np.full((steps, n_a), 1.0 / n_a)
        plans = [uniform]
        if self.config["warm_start"] and self._previous is not None:
            plans.insert(0, np.vstack([self._previous[1:], uniform])[:steps])
        while len(plans) < restarts:
            plans.append(self.rng.dirichlet(np.ones(n_a), size=steps))
        return np.stack(plans[:restarts], axis=1)

    def optimize(self, state: np.ndarray, steps: int, deadline: float | None
                 ) -> tuple[np.ndarray, np.ndarray, int, bool]:
        """Optimized plans (K, R, N_a), their relaxed values (R,), the number of updates, and whether every restart
        stopped before the update limit and the deadline."""
        mu0 = self.model.point_marginals(state)
        plans = self._initial_plans(steps)
        values, grads = self.model.value_and_grad(mu0, plans, self._final)
        step = np.full(plans.shape[1], float(self.config["step_size"]))
        active = np.ones(plans.shape[1], dtype=bool)
        history = [values.copy()]
        updates = 0
        while updates < int(self.config["updates"]) and active.any():
            if deadline is not None and time.monotonic() >= deadline:
                break
            tangent = grads - grads.mean(axis=2, keepdims=True)
            scale = np.abs(tangent).max(axis=(0, 2))
            active &= scale > _FLAT_GRAD * np.maximum(1.0, np.abs(grads).max(axis=(0, 2)))
            if not active.any():
                break
            move = np.where(active, step / np.where(scale > 0, scale, 1.0), 0.0)
            candidate = project_simplex(plans + move[None, :, None] * tangent)
            new_values, new_grads = self.model.value_and_grad(mu0, candidate, self._final)
            updates += 1
            better = active & (new_values > values + _SCORE_TOL * np.maximum(1.0, np.abs(values)))
            plans[:, better] = candidate[:, better]
            values[better], grads[:, better] = new_values[better], new_grads[:, better]
            step = np.where(better, np.minimum(step * _GROW, _MAX_STEP), np.where(active, step * _SHRINK, step))
            active &= step >= _MIN_STEP
            history.append(values.copy())
            if len(history) > _WINDOW:
                gained = values - history[-1 - _WINDOW]
                active &= gained > _STALL_TOL * np.maximum(1.0, np.abs(values))
        return plans, values, updates, not active.any()

    def marginals(self, state: np.ndarray, steps: int, rounded: bool = False) -> np.ndarray:
        """The optimized open-loop action marginals (K, N_a) of ``steps`` steps from ``state`` after at most
        ``updates`` updates (no deadline, so a seeded run replays), unpolished: the restart of largest relaxed value,
        or with ``rounded`` the best of the polish's seeds (the rounded restarts and the constant plans, scored by the
        forward pass) as one-hot rows; the next call warm-starts from them shifted by one step (the THTS rollout
        policy, ``planner.agents.thts``)."""
        plans, values, _, _ = self.optimize(state, steps, None)
        if not rounded:
            self._previous = plans[:, int(np.argmax(values))]
            return self._previous
        n_a = self.mdp.n_actions
        seeds = np.concatenate([_first_best(plans, axis=2), np.tile(np.arange(n_a), (steps, 1))], axis=1)  # (K, S)
        eye = np.eye(n_a)
        scores = self.model.rollout(self.model.point_marginals(state), list(eye[seeds]))
        self._previous = eye[seeds[:, int(_first_best(scores, axis=0))]]
        return self._previous

    def polish(self, state: np.ndarray, plan_actions: np.ndarray, scores: np.ndarray, deadline: float | None,
               max_sweeps: int = _MAX_SWEEPS, positions: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Coordinate ascent on deterministic plans ``plan_actions`` (K, B) with values ``scores`` (B,): sweep the
        steps 0..positions-1 (default all K), at each trying every flat action for every plan in one batched pass,
        keep improvements (at step 0 among the actions legal in the decision's state only), until a sweep improves
        nothing or ``max_sweeps`` sweeps. Returns the improved plans, their
        values and the number of sweeps."""
        k_steps, b = plan_actions.shape
        n_a = self.mdp.n_actions
        mu0 = self.model.point_marginals(state)
        eye = np.eye(n_a)
        sweeps = 0
        improved = True
        while improved and sweeps < max_sweeps:
            if deadline is not None and time.monotonic() >= deadline:
                break
            improved, sweeps = False, sweeps + 1
            for t in range(k_steps if positions is None else positions):
                trial = np.repeat(plan_actions, n_a, axis=1)                            # (K, B*N_a)
                trial[t] = np.tile(np.arange(n_a), b)
                values = self.model.rollout(mu0, list(eye[trial]), self._final).reshape(b, n_a)
                if t == 0 and self.legal_now is not None:  # the first step tries the legal actions only
                    values = np.where(self.legal_now, values, -np.inf)
                pick = _first_best(values, axis=1)
                gain = values[np.arange(b), pick] > scores + _SCORE_TOL * np.maximum(1.0, np.abs(scores))
                if gain.any():
                    improved = True
                    plan_actions[t, gain] = pick[gain]
                    scores = np.where(gain, values[np.arange(b), pick], scores)
        return plan_actions, scores, sweeps

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        after = steps_left - steps
        self._final = self.model.final_groups(self.leaf.final_rewards(after)) if self.leaf and after else None
        plans, values, updates, converged = self.optimize(state, steps, deadline)
        n_a = self.mdp.n_actions
        mu0 = self.model.point_marginals(state)
        # Seeds of the discrete polish: the rounded restarts and the N_a constant plans ("always a").
        seeds = np.concatenate([_first_best(plans, axis=2), np.tile(np.arange(n_a), (steps, 1))], axis=1)  # (K, R+N_a)
        legal = self.legal_now
        if legal is not None:  # the seeds start with a legal action: the rounded restarts' best legal one
            seeds[0, :plans.shape[1]] = _first_best(np.where(legal, plans[0], -np.inf), axis=1)
        scores = self.model.rollout(mu0, list(np.eye(n_a)[seeds]), self._final)
        if legal is not None:  # the constant plans of an illegal action are never polished
            scores = np.where(legal[seeds[0]], scores, -np.inf)
        # Polish budget, in table entries touched (deterministic, so decisions replay): full sweeps of every restart's
        # best seed when cheap, of the single best seed otherwise, and only the first step on the largest instances.
        work = n_a * steps * steps * self._entries
        keep = plans.shape[1] if plans.shape[1] * work <= _POLISH_BUDGET else 1
        top = np.argsort(-scores, kind="stable")[:keep]
        full = keep * work <= _POLISH_BUDGET
        polished, polished_scores, sweeps = self.polish(state, seeds[:, top].copy(), scores[top], deadline,
                                                        _MAX_SWEEPS if full else 1, None if full else 1)
        best = int(np.flatnonzero(polished_scores >= polished_scores.max()
                                  - _SCORE_TOL * max(1.0, abs(float(polished_scores.max()))))[0])
        plan = np.eye(n_a)[polished[:, best]]
        self._previous = plan
        # Ties among first actions whose polished continuation is equally good are broken by the agent's generator.
        firsts = np.full(n_a, -np.inf)
        np.maximum.at(firsts, polished[0], polished_scores)
        action = self.break_tie(firsts)
        return Diagnostics(action=action, value=float(firsts[action]), iterations=updates, converged=converged,
                           extra={"lookahead": steps, "relaxed_value": float(values.max()),
                                  "seed_value": float(scores.max()), "polish_sweeps": sweeps})
