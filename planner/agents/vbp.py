"""VBP: value belief propagation on the eps-smoothed Bethe planning objective, and its MaxEnt (lambda -> 0) variant.

The lookahead of K decisions is unrolled into a factor graph (``planner.agents.vbp_graph``) whose log potentials
are the transition probabilities and ``w * R`` with R(s_t, a_t) the reward terms (action costs included) on every
slice. VBP maximizes ``(1/w)(-E + (1 - eps) H_planning + eps H_marginal)`` by message passing
(``planner.agents.vbp_kernels``), damped in log space, eps annealed from 1 down to ``min_eps`` (hyperbolically, as
the paper's max(0.01, 1/iter)), on one of two schedules (below); the weight ``w = lam / range`` with range the largest
peak-to-peak range of a reward term (the paper's unit-range normalization, ``normalize``). ``mode=maxent`` solves
the MaxEnt objective E[R] + alpha H(policy) with additive rewards (the appendix's lambda -> 0 updates), w = 1 / range.

The action is the argmax of the slice-0 action belief (the product of every coupled factor's message to a_0); the
reported ``value`` is the smoothed Bethe objective of the chosen action in reward units: ``(1/w) log E[exp(w R)]``
for VBP (the best exponential utility in the one-variable case), ``E[R] + alpha * range * H`` for MaxEnt.
Messages of the previous decision, shifted one slice, can warm-start the next one (``warm_start``, entering the
schedule at ``min_eps``). With a leaf (option ``leaf``, ``planner.agents.leaf``; default none, the paper's protocol)
the expected leaf value of the steps after the window is a set of reward factors on the last slice
(``VBPGraph.with_final``), one graph and kernel per number of steps after the window, sharing the plain graph's
factors and work arrays; the reported value includes it.

Two schedules. ``flood`` (the default) updates every message of every slice in parallel, damped; eps steps every
``inner_iterations`` updates. ``sweep`` is the paper's ("alternating backward and forward schedules in an outer loop,
and solving each time slice to convergence in an inner loop"): an outer iteration solves the slices K-1 down to 0,
then 0 up to K-2, each with its slice messages held fixed (the forward messages into x_t, the backward ones into
x_{t+1}), then damps the slice message it produced; eps steps once per outer iteration. Both have the same fixed
points. ``preset=paper`` is the reference implementation's configuration (its ``agent_vbp.py`` defaults): sweep, at
most 500 outer iterations of at most 300 inner updates, inner and outer tolerance 0.01 (summed absolute change, log
units), slice messages damped with step 0.1 (``damping=0.9``: the weight of the old message), eps = 1/(1 + c it)
floored at 0.01 from outer iteration 248 on, lambda 0.3 on unit-range rewards, and the action of the best-valued of
the last 10 outer iterations. Where it differs from the reference code (google-deepmind/what_type_of_inference_is_
planning; ``shared/docs/reference-implementation-notes.md``):

* the objective is rddlsim's: K decisions with R(s_t, a_t), action costs included (the reference drops the action
  costs of sysadmin and game_of_life and adds the initial state's reward);
* reward terms are ordinary factors that receive cavity messages (the reference feeds them beliefs, counting their
  own message twice); a reward with an action axis whose parents a transition covers shares its region;
* the action is read from the product of every coupled factor's message to a_0 (the reference: entity 0's region);
* messages start uniform (the reference: Gumbel noise drawn per decision), so a decision is deterministic;
* a slice solve starts from the slice's messages of the previous outer iteration (the reference restarts them at
  zero) and measures its change over the messages to the parents and to the action (the reference: over all its
  inner messages, which include the variable-to-factor ones);
* eps = 1/(1 + c it) with c = (1/0.01 - 1)/248 = 0.399 (the reference: c = 0.4, floored at 247.5);
* the last slice is solved and damped like the others (the reference sets it directly);
* the best of the last 10 is judged by the smoothed Bethe value of the best action (the reference: its S_0).

Cost of ``preset=paper`` (bench/vbp_paper_profile.py, first decision of episode 0 of the evaluation's seeds, lookahead
9, CPU s): the schedule itself fixes most of the work, as eps steps once per outer iteration and the run stops only
at the final eps: game_of_life_5 runs 406 outer iterations (6,902 slice solves, 11,563 updates: 1 update per solve
at the median, 3 at the 90th percentile, 7 at most; never the cap of 300), game_of_life_10 all 500 (not converged;
24,408 updates, median 2, up to 77), sysadmin_5 279 (9,605 updates), sysadmin_10 412 (17,446). The arrays are tiny
(game_of_life_5: 5 groups, 2,700 parent configurations), so an update was numpy call overhead: about 80 calls per
group, each on quantities of all K slices. The sweep therefore solves slices with ``planner.agents.vbp_sweep`` (every
factor of the slice in one set of arrays; the same updates up to float rounding) and values only the last 10 outer
iterations for ``readout=best_recent``. CPU s per decision, the kernel's solve against the fused one's first version
paired in one process (``--compare``): game_of_life_5 17.1 / 7.0, game_of_life_10 46.5 / 18.0, sysadmin_5 16.2 / 5.1,
sysadmin_10 63.9 / 15.8; the current version in a later run: 5.2, 14.6, 4.6 and 13.1 (0.4-0.7 ms per update). The
same actions, outer iterations and slice updates, values within 1e-11 (tests/agents/test_vbp_sweep.py; the reference
decisions of tests/data/reference_vbp: the same 14 actions, 6 of 7 on game_of_life_5 and 4 of 4 on sysadmin_1 as
the reference code). The rest is the schedule's 4,700-8,500 slice solves per decision. Played (``ippc evaluate
--local``, lookahead 9, the evaluation's seeds, episodes 0 and 1 only, paired against the full store's runs of the
defaults, ARollout and SOGBOFA-style on the same episodes): game_of_life_10 611 (1 episode; defaults 507, ARollout
585, SOGBOFA 564), game_of_life_5 273 (2 episodes: -48.5 +- 17.5 against the defaults, +17.0 +- 34.0 against
ARollout, -25.0 +- 11.0 against SOGBOFA), sysadmin_5 547.6 (2 episodes: -5.0 +- 2.0, -51.5 +- 8.5, -23.0 +- 14.0),
sysadmin_10 685.5 (1; 676.5,
696.8, 742.8): too few episodes to choose defaults by. The preset reaches its final eps on every decision but meets
``tol`` within 500 outer iterations on 164 of the 240 (game_of_life_10 21 of 40, sysadmin_5 episode 0 23 of 40).

Defaults come from bench/vbp_schedule.py on the stochastic instances game_of_life and sysadmin 1, 5 and 10 at lookahead
9 (the paper's claim lives there; 5 episodes on the evaluation seeds, common random numbers, paired against ARollout and
SOGBOFA), and from agreement with the reference code's decisions (tests/data/reference_vbp): 100 updates with damping
0.8 and eps annealed over 75 steps. The run is recorded in tests/data/vbp_frontier/frontier.json (IPPC-style score over
the six instances / median CPU s per decision: fast 0.802 / 0.093, defaults 0.932 / 0.208, 200 updates over 150 steps
0.896 / 0.513); the rule, checked by tests/agents/test_vbp_frontier.py, is the best-scoring VBP configuration within 1
CPU s per decision. The earlier defaults (40 updates, eps over 30 steps, chosen by regret on instance 1 and kept as the
preset ``fast``) collapse on game_of_life_10 (359 against 562) and agree with the reference on 2 of 7 game_of_life_5
decisions (7 of 7 now, and 4 of 4 on sysadmin_1); 200 updates over 150 steps cost twice as much and were not better on
any of the six instances. ``min_eps`` 0.1 is clearly worse than 0.01; the warm start did not save iterations (the
flooding schedule rarely meets ``tol`` either way) and chose worse in 3 of 4 instances, so it is off. ``invariants``
restricts every factor's parent configurations to the MDP's exactly-one / at- most-one groups: 8-30x faster on
crossing_traffic, elevators and skill_teaching 10 (measured with the earlier per-configuration kernel), but the hard
constraint between variables that the (relaxed, per-factor) policy drives sends consistency penalties backwards as if
they were values, and returns collapse (10 episodes, skill_teaching_1: -94 instead of 70; elevators_1: -67 instead of
-48), so it is off.

On elevators_1 at lookahead 9 these defaults lose to ``fast`` (10 episodes, paired: -61.9 against -45.0, +17.0 +- 4.0
for fast; exact -43.85 over 30), for two reasons measured with bench/vbp_iterations.py (regret against the exact Q of
the steps left, on states the agents visit). At eps 0.01 the flooding updates do not converge (largest change 0.1-0.8
for damping 0.8, 0.9 and 0.95) and the slice-0 argmax alternates in step across states, so a fixed number of updates is
a lottery on the phase: on the defaults' own states update 100 has regret 0.467 per decision, updates 85 and 125 0.003.
``hold`` (stop once eps is final and the argmax has held that many updates) removes the lottery (regret 0.003 there,
stops at 85 on average); ``hold=10, iterations=150`` gains +5.8 +- 2.1 on elevators_1 but loses -36.4 +- 16.1 on
game_of_life_5 (5 episodes: there the argmax holds through the end of the anneal and the rule stops at update 77 on
average, where the defaults run to 98 and choose better), so it is off. The rest of the loss on elevators is the
annealing path: on the states the better policies reach, the slowly annealed messages (anneal 75) choose with regret
0.30-0.48 wherever they stop, also once they nearly converge, and so do the converged smoother objectives (``min_eps``
0.03: 0.32, 0.1: 0.27, ``lam`` 0.1: 0.36), while anneal 30 chooses with 0.05-0.14: there the eps path carries the smooth
solution's plan down to eps 0.01. game_of_life needs that slow path (the reference decisions: 7 of 7 with anneal 75, 4
of 7 with anneal 30 and hold), so no flooding schedule tried fixes both; choosing between the two runs by their reported
value does not either (regret 0.16 on elevators, 4 of 7 reference decisions). Neither damping 0.9 (-1.5 +- 1.3), lam 1
(-1.8 +- 1.5), anneal 30 with 100 updates (+4.4 +- 4.8) nor 85 updates (3 episodes, +1.8) closed the gap on elevators_1.

Run with ``OPENBLAS_NUM_THREADS=1`` on a shared machine: the small matrix products here lose 10x to BLAS threads
fighting over busy cores.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.leaf import LEAF_OPTION, leaf_for
from planner.agents.vbp_graph import VBPGraph
from planner.agents.vbp_kernels import Messages, VBPKernel
from planner.agents.vbp_sweep import SliceSolver
from planner.mdp import FactoredMDP

READOUT_WINDOW = 10  # readout=best_recent: the number of last outer iterations (sweep schedule) compared


def eps_schedule(step: int, anneal: int, min_eps: float) -> float:
    """Hyperbolic annealing: 1 at step 0, ``min_eps`` from step ``anneal`` on (1 / (1 + c step), floored)."""
    if anneal <= 0:
        return min_eps
    rate = (1.0 / min_eps - 1.0) / anneal
    return max(min_eps, 1.0 / (1.0 + rate * step))


class VBPAgent(Agent):
    """Value belief propagation (the paper's main planner); ``mode=maxent`` for MaxEnt VBP."""

    name = "vbp"
    supports_intermediates = True   # schedule=flood only, leaf=none (see ``__init__``)
    # sweep schedule: solve slices with the fused arrays of ``planner.agents.vbp_sweep`` where they apply (the same
    # updates up to float rounding, 5-10x fewer numpy calls); False: ``VBPKernel.solve_slice`` (tests compare the two)
    fused_slices = True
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
        Option("anneal", int, 75, "number of eps steps from 1 down to min_eps (vbp; 0 = start at min_eps)",
               minimum=0),
        Option("schedule", str, "flood", "flood: every message updated in parallel; sweep: the paper's backward and "
               "forward sweeps over the slices, each slice solved in an inner loop", choices=("flood", "sweep")),
        Option("inner_iterations", int, 1, "flood: message updates per eps step; sweep: at most this many updates "
               "per slice solve", minimum=1),
        Option("step_tol", float, 0.0, "flood: an eps step also ends once no message changes by more than this "
               "(0: every step lasts inner_iterations updates)", minimum=0.0),
        Option("inner_tol", float, 0.01, "sweep: a slice solve stops once its messages change by at most this "
               "(summed, log units)", minimum=0.0),
        Option("iterations", int, 100, "flood: maximum number of message updates per decision; sweep: maximum "
               "number of outer iterations (one backward and one forward sweep, one eps step each)", minimum=1),
        Option("hold", int, 0, "flood: also stop once eps is final and the slice-0 action (the argmax of its scores) "
               "has not changed for this many updates (0: off; see the module docstring)", minimum=0),
        Option("tol", float, 1e-3, "stop once eps is final and no message changes by more than this (flood: "
               "largest change of a message read as a distribution; sweep: summed change of the slice messages, "
               "log units)", minimum=0.0),
        Option("readout", str, "last", "sweep: the action of the last outer iteration, or of the best-valued of "
               f"the last {READOUT_WINDOW} at the final eps (best_recent, as the reference code)",
               choices=("last", "best_recent")),
        Option("warm_start", bool, False, "start from the previous decision's messages shifted by one step"),
        Option("invariants", bool, False, "drop the parent configurations that the MDP's invariants exclude (faster on "
                                              "large factors, but measured harmful: see the module docstring)"),
        LEAF_OPTION,
    )

    presets = {
        # the reference implementation's schedule (its agent_vbp.py defaults; see the module docstring)
        "paper": {"schedule": "sweep", "iterations": 500, "inner_iterations": 300, "inner_tol": 0.01,
                  "damping": 0.9, "anneal": 248, "min_eps": 0.01, "lam": 0.3, "normalize": True, "tol": 0.01,
                  "readout": "best_recent", "warm_start": False},
        # the defaults before the schedule study of bench/vbp_schedule.py (chosen on instance 1): 2.5x cheaper
        "fast": {"iterations": 40, "anneal": 30},
    }

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        cfg = self.config
        if mdp.intermediates and (cfg["schedule"] != "flood" or cfg["leaf"] != "none"):
            raise AgentError(f"agent vbp: {mdp.name} has {mdp.n_intermediates} intermediate variables, which only "
                             f"schedule=flood with leaf=none supports (got schedule={cfg['schedule']}, "
                             f"leaf={cfg['leaf']})")
        self.maxent = cfg["mode"] == "maxent"
        self.graph = VBPGraph(mdp, use_invariants=cfg["invariants"])
        scale = self.graph.reward_scale if cfg["normalize"] else 1.0
        weight = 1.0 / scale if self.maxent else cfg["lam"] / scale
        if cfg["schedule"] == "flood" and cfg["iterations"] < cfg["inner_iterations"]:
            raise AgentError(f"agent vbp: iterations ({cfg['iterations']}) must be at least inner_iterations "
                             f"({cfg['inner_iterations']})")
        self.kernel = VBPKernel(self.graph, weight, self.maxent)     # the kernel of the current decision
        self.leaf = leaf_for(cfg["leaf"], mdp)
        if self.leaf is not None and cfg["warm_start"]:
            raise AgentError("agent vbp: warm_start needs leaf=none (the window's last slice changes with the leaf)")
        self._kernels = {0: self.kernel}                              # steps after the window -> kernel
        self._previous: Messages | None = None
        self._solvers: dict[int, SliceSolver | None] = {}               # id(kernel) -> its fused slice solver
        # diagnostics (bench/vbp_iterations.py): called after every flooding update with (messages, eps)
        self.on_update: Callable[[Messages, float], None] | None = None

    def kernel_for(self, steps_after: int) -> VBPKernel:
        """The kernel of a window followed by ``steps_after`` steps: the plain one without a leaf or at the horizon,
        else the plain graph with the leaf's final reward terms (built once per ``steps_after``)."""
        if self.leaf is None or not steps_after:
            return self._kernels[0]
        if steps_after not in self._kernels:
            base = self._kernels[0]
            graph = base.graph.with_final(self.leaf.final_rewards(steps_after))
            self._kernels[steps_after] = VBPKernel(graph, base.weight, self.maxent, base=base)
        return self._kernels[steps_after]

    def slice_solve(self) -> Callable[..., tuple[np.ndarray | None, int, float]]:
        """The slice solve of the current kernel: the fused one (``fused_slices``) where it applies, else the
        kernel's own; same signature and returns as ``VBPKernel.solve_slice``."""
        kernel = self.kernel
        if id(kernel) not in self._solvers:
            self._solvers[id(kernel)] = SliceSolver(kernel) if SliceSolver.supports(kernel) else None
        solver = self._solvers[id(kernel)]
        return solver.solve if solver is not None and self.fused_slices else kernel.solve_slice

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
        if self.config["schedule"] == "sweep":
            return self._plan_sweep(state, steps, deadline)
        cfg = self.config
        previous = self._previous if cfg["warm_start"] else None
        warm = previous is not None
        if previous is not None:
            msg = self.kernel.shifted(previous, state, steps)
            first_step = cfg["anneal"]
        else:
            msg = self.kernel.initial(state, steps)
            first_step = 0
        inner, step_tol, hold = cfg["inner_iterations"], cfg["step_tol"], cfg["hold"]
        final_step = 0 if self.maxent else cfg["anneal"]
        converged = held = False
        step, in_step = first_step, 0
        action, same = -1, 0                  # hold: the slice-0 argmax and for how many updates it has not changed
        tau = self.temperature(step)
        for _ in range(cfg["iterations"]):
            tau = self.temperature(step)
            delta = self.kernel.iterate(msg, tau, cfg["damping"])
            in_step += 1
            if self.on_update is not None:
                self.on_update(msg, tau)
            if step >= final_step and delta <= cfg["tol"]:
                converged = True
                break
            if hold:
                scores = self.kernel.action_scores(msg)
                best = int(np.argmax(scores if self.legal_now is None else np.where(self.legal_now, scores, -np.inf)))
                same = same + 1 if best == action else 1
                action = best
                if step >= final_step and same >= hold:
                    held = True
                    break
            if deadline is not None and time.monotonic() >= deadline:
                break
            if in_step >= inner or (step_tol > 0 and delta <= step_tol):
                step, in_step = step + 1, 0
        msg.extra["warm"] = float(warm)
        msg.extra["held"] = float(held)
        return msg, tau, converged

    def _plan_sweep(self, state: np.ndarray, steps: int, deadline: float | None) -> tuple[Messages, float, bool]:
        """The paper's schedule: outer iterations of a backward then a forward sweep over the slices, each slice
        solved to ``inner_tol`` (at most ``inner_iterations`` updates) with its slice messages fixed, the slice
        messages damped after each solve; eps steps once per outer iteration; stop once eps is final and the
        summed change of the slice messages is at most ``tol``. ``readout=best_recent`` keeps, of the last
        ``READOUT_WINDOW`` outer iterations at the final eps, the one whose value is highest."""
        cfg, kernel = self.config, self.kernel
        previous = self._previous if cfg["warm_start"] else None
        warm = previous is not None
        msg = (kernel.shifted(previous, state, steps) if previous is not None
               else kernel.initial(state, steps, sweep=True))
        assert msg.B is not None
        first_step = cfg["anneal"] if warm else 0
        final_step = 0 if self.maxent else cfg["anneal"]
        damping, inner, inner_tol = cfg["damping"], cfg["inner_iterations"], cfg["inner_tol"]
        solve_slice = self.slice_solve()
        recent: deque[tuple[float, Messages]] = deque(maxlen=READOUT_WINDOW)       # (tau, messages), valued at the end
        converged = False
        tau = self.temperature(first_step)
        updates = 0
        for it in range(cfg["iterations"]):
            step = first_step + it
            tau = self.temperature(step)
            change = 0.0
            for t in range(steps - 1, -1, -1):
                _, n, _ = solve_slice(msg, t, tau, inner, inner_tol, child=False)
                updates += n
                msg.B[:, t], c = kernel.damp(msg.B[:, t], kernel.backward_message(msg, t), damping)
                change += c
            for t in range(steps - 1):
                proposal, n, _ = solve_slice(msg, t, tau, inner, inner_tol, child=True)
                updates += n
                assert proposal is not None
                msg.F[:, t + 1], c = kernel.damp(msg.F[:, t + 1], proposal, damping)
                change += c
            msg.iterations = it + 1
            msg.delta = change
            msg.changes.append(change)
            final = step >= final_step
            if final and cfg["readout"] == "best_recent":
                recent.append((tau, msg.copy()))
            if final and change <= cfg["tol"]:
                converged = True
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
        msg.extra["warm"] = float(warm)
        msg.extra["slice_updates"] = float(updates)
        if recent:
            best = max(recent, key=lambda item: float(self._action_values(item[1], item[0], steps)[1].max()))[1]
            best.extra, best.iterations, best.delta, best.changes = msg.extra, msg.iterations, msg.delta, msg.changes
            msg = best
        return msg, tau, converged

    def _action_values(self, msg: Messages, tau: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(N_a,) action scores Tot(a_0) and (N_a,) the value of choosing each action: the smoothed Bethe objective
        plus tau log q(a_0), in reward units."""
        scores = self.kernel.action_scores(msg)
        phi = self.kernel.free_energy(msg, tau)
        log_q = (scores - tau * _logsumexp(scores / tau)) / tau          # log q(a_0)
        # the smoothing credits tau log N_a to every slice whose action reaches no factor (the last slice of a
        # state-reward MDP): an artefact of eps > 0 that no action can change, so it is not part of the value
        graph = self.kernel.graph
        free = int(np.sum(graph.coupled_count(steps) == 0))
        phi -= tau * free * np.log(self.mdp.n_actions)
        return scores, (phi + tau * log_q) / self.kernel.weight + steps * graph.reward_shift + graph.final_shift

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        self.kernel = self.kernel_for(steps_left - steps)
        msg, tau, converged = self.plan(state, steps, deadline)
        scores, values = self._action_values(msg, tau, steps)
        action = self.break_tie(scores / tau)
        self._previous = msg
        extra: dict[str, float | int | str | bool] = {"lookahead": steps, "eps": tau, "delta": msg.delta,
                                                      "warm": bool(msg.extra["warm"])}
        if "held" in msg.extra:
            extra["held"] = bool(msg.extra["held"])
        if "slice_updates" in msg.extra:
            extra["slice_updates"] = int(msg.extra["slice_updates"])
        return Diagnostics(action=action, value=float(values[action]), iterations=msg.iterations,
                           converged=converged, extra=extra)


def _logsumexp(x: np.ndarray) -> float:
    top = float(x.max())
    return top + float(np.log(np.exp(x - top).sum()))
