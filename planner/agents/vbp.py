"""VBP: value belief propagation on the eps-smoothed Bethe planning objective, and its MaxEnt (lambda -> 0) variant.

The lookahead of K decisions is unrolled into a factor graph (``planner.agents.vbp_graph``) whose log potentials
are the transition probabilities and ``w * R`` with R(s_t, a_t) the reward terms (action costs included) on every
slice. VBP maximizes ``(1/w)(-E + (1 - eps) H_planning + eps H_marginal)`` by message passing
(``planner.agents.vbp_kernels``): all messages updated in parallel, damped in log space, eps annealed from 1 down to
``min_eps`` (hyperbolically, as the paper's max(0.01, 1/iter)); the weight ``w = lam / range`` with range the largest
peak-to-peak range of a reward term (the paper's unit-range normalization, ``normalize``). ``mode=maxent`` solves
the MaxEnt objective E[R] + alpha H(policy) with additive rewards (the appendix's lambda -> 0 updates), w = 1 / range.

The action is the argmax of the slice-0 action belief (the product of every coupled factor's message to a_0); the
reported ``value`` is the smoothed Bethe objective of the chosen action in reward units: ``(1/w) log E[exp(w R)]``
for VBP (the best exponential utility in the one-variable case), ``E[R] + alpha * range * H`` for MaxEnt.
Messages of the previous decision, shifted one slice, can warm-start the next one (``warm_start``, entering the
schedule at ``min_eps``).

Defaults come from bench/vbp.py on instance 1 of the IPPC 2011 domains (regret of the chosen action against exact
backward induction, and episode returns): 40 updates with damping 0.8 and eps annealed over 30 steps choose as well as
80 or 150 updates (more updates at eps = 0.01 drift, they do not converge to a tighter tolerance); min_eps 0.1 is
clearly worse than 0.01; the warm start did not save iterations (the flooding schedule rarely meets ``tol`` either
way) and chose worse in 3 of 4 instances, so it is off. ``invariants`` restricts every factor's parent configurations
to the MDP's exactly-one / at-most-one groups: 8-30x faster on crossing_traffic, elevators and skill_teaching 10, but
the hard constraint between variables that the (relaxed, per-factor) policy drives sends consistency penalties
backwards as if they were values, and returns collapse (10 episodes, skill_teaching_1: -94 instead of 70;
elevators_1: -67 instead of -48), so it is off.

Run with ``OPENBLAS_NUM_THREADS=1`` on a shared machine: the small matrix products here lose 10x to BLAS threads
fighting over busy cores.
"""

from __future__ import annotations

import time

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.vbp_graph import VBPGraph
from planner.agents.vbp_kernels import Messages, VBPKernel
from planner.mdp import FactoredMDP


def eps_schedule(step: int, anneal: int, min_eps: float) -> float:
    """Hyperbolic annealing: 1 at step 0, ``min_eps`` from step ``anneal`` on (1 / (1 + c step), floored)."""
    if anneal <= 0:
        return min_eps
    rate = (1.0 / min_eps - 1.0) / anneal
    return max(min_eps, 1.0 / (1.0 + rate * step))


class VBPAgent(Agent):
    """Value belief propagation (the paper's main planner); ``mode=maxent`` for MaxEnt VBP."""

    name = "vbp"
    options = (
        SEED_OPTION,
        LOOKAHEAD_OPTION,
        Option("mode", str, "vbp", "vbp: eps-smoothed planning objective; maxent: E[R] + alpha H(policy)",
               choices=("vbp", "maxent")),
        Option("lam", float, 0.3, "risk parameter lambda on rewards normalized to unit range (vbp)",
               minimum=1e-6, maximum=100.0),
        Option("alpha", float, 0.1, "policy-entropy weight on rewards normalized to unit range (maxent)",
               minimum=1e-4, maximum=100.0),
        Option("normalize", bool, True, "divide rewards by the largest peak-to-peak range of a reward term"),
        Option("damping", float, 0.8, "weight of the old message in each damped update (0 = no damping)",
               minimum=0.0, maximum=0.99),
        Option("min_eps", float, 0.01, "final smoothing eps of the planning entropy (vbp)", minimum=1e-6,
               maximum=1.0),
        Option("anneal", int, 30, "number of eps steps from 1 down to min_eps (vbp; 0 = start at min_eps)",
               minimum=0),
        Option("inner_iterations", int, 1, "message updates per eps step", minimum=1),
        Option("iterations", int, 40, "maximum number of message updates per decision", minimum=1),
        Option("tol", float, 1e-3, "stop once eps is final and no message changes by more than this", minimum=0.0),
        Option("warm_start", bool, False, "start from the previous decision's messages shifted by one step"),
        Option("invariants", bool, False, "drop the parent configurations that the MDP's invariants exclude (faster on "
                                              "large factors, but measured harmful: see the module docstring)"),
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        cfg = self.config
        self.maxent = cfg["mode"] == "maxent"
        self.graph = VBPGraph(mdp, use_invariants=cfg["invariants"])
        scale = self.graph.reward_scale if cfg["normalize"] else 1.0
        weight = 1.0 / scale if self.maxent else cfg["lam"] / scale
        if cfg["iterations"] < cfg["inner_iterations"]:
            raise AgentError(f"agent vbp: iterations ({cfg['iterations']}) must be at least inner_iterations "
                             f"({cfg['inner_iterations']})")
        self.kernel = VBPKernel(self.graph, weight, self.maxent)
        self._previous: Messages | None = None

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._previous = None

    def temperature(self, step: int) -> float:
        """The action temperature at eps step ``step``: annealed eps (vbp) or alpha (maxent)."""
        if self.maxent:
            return float(self.config["alpha"])
        return eps_schedule(step, self.config["anneal"], self.config["min_eps"])

    def plan(self, state: np.ndarray, steps: int, deadline: float | None = None) -> tuple[Messages, float, bool]:
        """Run VBP for ``steps`` decisions from ``state`` (n,); returns (messages, final temperature, converged)."""
        cfg = self.config
        previous = self._previous if cfg["warm_start"] else None
        warm = previous is not None
        if previous is not None:
            msg = self.kernel.shifted(previous, state, steps)
            first_step = cfg["anneal"]
        else:
            msg = self.kernel.initial(state, steps)
            first_step = 0
        inner = cfg["inner_iterations"]
        final_step = 0 if self.maxent else cfg["anneal"]
        converged = False
        tau = self.temperature(first_step)
        for it in range(cfg["iterations"]):
            step = first_step + it // inner
            tau = self.temperature(step)
            delta = self.kernel.iterate(msg, tau, cfg["damping"])
            if step >= final_step and delta <= cfg["tol"]:
                converged = True
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
        msg.extra["warm"] = float(warm)
        return msg, tau, converged

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        msg, tau, converged = self.plan(state, steps, deadline)
        scores = self.kernel.action_scores(msg)
        action = self.break_tie(scores / tau)
        phi = self.kernel.free_energy(msg, tau)
        log_q = (scores - tau * _logsumexp(scores / tau)) / tau          # log q(a_0)
        # the smoothing credits tau log N_a to every slice whose action reaches no factor (the last slice of a
        # state-reward MDP): an artefact of eps > 0 that no action can change, so it is not part of the value
        free = int(np.sum(self.graph.coupled_count(steps) == 0))
        phi -= tau * free * np.log(self.mdp.n_actions)
        value = (phi + tau * log_q[action]) / self.kernel.weight + steps * self.graph.reward_shift
        self._previous = msg
        return Diagnostics(action=action, value=float(value), iterations=msg.iterations, converged=converged,
                           extra={"lookahead": steps, "eps": tau, "delta": msg.delta,
                                  "warm": bool(msg.extra["warm"])})


def _logsumexp(x: np.ndarray) -> float:
    top = float(x.max())
    return top + float(np.log(np.exp(x - top).sum()))
