"""VI LP planner: the local-polytope LP of the paper's additive-limit Lemma, solved with OR-Tools GLOP.

For every first action a0 the LP value ``LP(a0) = R(s, a0) + max E[sum_{1<=t<K} R(s_t, a_t)]`` over the local
polytope (``planner.agents.vilp_model`` documents the variables and constraints) upper-bounds the optimal expected
K-step reward ``Q*_K(s, a0)``; the agent plays the argmax (ties broken by ``break_tie``).

One GLOP model per (lookahead, invariants) is built once from sparse arrays (``fill_model_from_sparse_data`` ->
``MPModelProto`` -> ``pywraplp.Solver.LoadModelFromProto``) and kept: a decision only changes the bounds of the
slice-1 singleton marginals (the exact next-state distributions under (s, a0)), so GLOP re-solves warm from its last
basis. The arrays (and the layout they come from) are shared by the process's later agents of the same MDP and
options (``share_models``, ``planner.agents.vilp_cache``): each agent loads them into its own solver, so its decisions
are unchanged; the solver state is not shared. First actions with the same next-state distributions and immediate
reward share one solve; when all of them are the same (e.g. crossing_traffic once the robot is gone) the choice is a
pure tie and no LP is solved (``Diagnostics.value`` is None, ``extra["skipped"]`` says why) unless ``solve_ties`` is
set.

Reduced LP (``reduce``, exact; ``planner.agents.vilp_support``): the values that no first action of the decision
reaches at slice 1 (the robot's other cells in navigation and crossing_traffic) pin many columns of the LP to zero in
every feasible solution, slice after slice; the decision solves the LP without them, which has the same value and
dual bounds for each of its first actions. The reduced model is built and loaded per decision (solved cold, then
warm across the decision's first actions) and solved again at the next decision while it covers that decision's
columns; when fewer than 1 - ``FULL_FRACTION`` of the columns are pinned (game_of_life, sysadmin: none) the decision
solves the whole model, warm from the previous decision. Measured at lookahead 9 (CPU s, whole / reduced, first
decision of the own episode on a loaded machine): navigation_10 25.8 / 1.5, crossing_traffic_10 19.1 / 0.9,
recon_10 4.3 / 2.1, skill_teaching_10 5.0 / 3.6 (then 2.2-2.4 / 1.2-1.8), same actions, values within 1e-11.

Pruning by LP duality (``prune``, exact): only the bounds of the fixed ``mu_1`` columns differ between first actions,
so an optimal dual solution of one first action's LP stays dual feasible for every other, and weak duality gives
``LP(a) <= LP(b) + R(s, a) - R(s, b) + d_b . (mu_1(a) - mu_1(b))`` with ``d_b`` the reduced costs of the ``mu_1``
columns at b's optimum. First actions are solved best bound first (the previous decision's action first, else the
noop), each solve tightening every bound, until no unsolved action's bound reaches the best LP value found (minus
``PRUNE_TOL``): the argmax is the same as with every action solved, but the pruned actions have no LP value (NaN in
``last_values``; ``last_bounds`` holds the bounds, ``Diagnostics.extra["pruned"]`` their number). Measured on
sysadmin_inst_mdp__10 at lookahead 9: after the noop's solve alone 32-47 of the 50 other first actions are pruned.
A re-solve with the dual simplex is also handed that pruning threshold as GLOP's ``objective_lower_limit``: its dual
objective bounds the LP value from above, so once it falls below the threshold the action cannot be the argmax and
the solve stops early (``extra["stopped_at_floor"]``; the action counts as pruned).

MathOpt (options ``stop_bounds``, ``best_start``; exact, on by default since issue 11: the same actions as pywraplp's
GLOP on 288 decisions of instances 1, 5 and 10, values within 2e-14; false for both solves through pywraplp;
``planner.agents.vilp_mathopt``): the same
GLOP through MathOpt's core solver, which keeps the dual solution of a re-solve stopped at its floor: with
``stop_bounds`` that dual feasible solution bounds every first action like an optimal one; with ``best_start`` a dual
simplex solve starts from the basis, among those of the previous decision's solves (and, for a decision's first
solve, its own), whose dual solution bounds its first action lowest: when states recur, as in recon_10, that basis
is often optimal already (0-400 iterations instead of 2-4K). Measured and not adopted (game_of_life_10, lookahead 9,
dual simplex iterations of a decision's first solve): the previous decision's optimal basis shifted one slice (slice t
from slice t+1), 5.9-7.2K instead of 3.0-4.1K warm; a given basis for a re-solve from this decision's own solves
costs a refactorization and fresh pricing norms (50-75 ms on sysadmin_10) for no fewer iterations.

Failures never crash a decision: when the invariant model is infeasible for an action (a state outside the reachable
set can break an invariant) that action is re-solved without invariants; an action whose LP still does not reach
OPTIMAL (or that the deadline cut off) gets no LP value, and if no action has one the agent falls back to the
immediate reward R(s, a). ``Diagnostics.extra`` records every such event.

Leaf (option ``leaf``, ``planner.agents.leaf``): the leaf's final reward terms for the steps after the window join the
reward factors of the LP's last slice (at lookahead 1, the immediate rewards); the leaf changes with the steps left,
so with a leaf the model is rebuilt when they change.

Intermediate variables (deterministic ones; ``FactoredMDP.intermediates``): every slice of the LP has singleton
marginals for them and their tables as factors of the slice (``planner.agents.vilp_model``, rows (i)); the first
action's slice-0 quantities (R(s, a0), ``mu_1``) are exact, computed on the extended state of (s, a0). The LP still
bounds the optimum from above. A stochastic intermediate, and a leaf, are refused by name.

Deadline: first actions are solved in index order (noop first; when pruning, the previous action first and then best
bound first); every solve gets the time left as GLOP's time limit, the first one included, and no new solve starts
once the deadline has passed. A decision whose deadline passes before any solve finished plays the best immediate
reward R(s, a) (``extra["lp_fallback"]`` says so, ``extra["deadline_hit"]`` is set).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from ortools.linear_solver import pywraplp
from ortools.linear_solver.python import model_builder_helper as mbh

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.leaf import LEAF_OPTION, leaf_for
from planner.agents.vilp_cache import SHARED
from planner.agents.vilp_factors import SPLIT_TREES, Layout, build_layout
from planner.agents.vilp_mathopt import INFEASIBLE as MATHOPT_INFEASIBLE
from planner.agents.vilp_mathopt import OPTIMAL as MATHOPT_OPTIMAL
from planner.agents.vilp_mathopt import STOPPED as MATHOPT_STOPPED
from planner.agents.vilp_mathopt import TIME_LIMIT as MATHOPT_TIME_LIMIT
from planner.agents.vilp_mathopt import MathOptGlop
from planner.agents.vilp_model import LPModel, build_model
from planner.agents.vilp_support import SupportMaps, alive_columns, reduced_model, support_maps
from planner.mdp import FactoredMDP, RewardTerm

T = TypeVar("T")

# Without presolve GLOP keeps its basis when only bounds change, and a re-solve starts from it (measured on
# sysadmin_inst_mdp__1, lookahead 9: ~20 dual simplex iterations per re-solve instead of ~450 cold). Maros' initial
# basis cuts the cold solve (navigation_inst_mdp__10, lookahead 9: 11.6 s CPU instead of 31.8 s).
SIMPLEX_PARAMETERS = {
    "dual": "use_preprocessing: false, use_dual_simplex: true, initial_basis: MAROS",
    "primal": "use_preprocessing: false, use_dual_simplex: false, initial_basis: MAROS",
}
# simplex=auto: re-solves use the dual simplex, which suits bound changes, until the median of its first PROBE_SOLVES
# re-solves after the model's first decision (whose re-solves start from the cold basis) exceeds EXPLORE_FRACTION x
# rows iterations; then the next PROBE_SOLVES re-solves without a pruning floor use the primal simplex (those with a
# floor keep the dual simplex, which can stop at it: probing them with the primal simplex, which cannot, cost recon_10
# 12.7 instead of 2.3 CPU s in the probing decision, game_of_life_10 9.7 instead of 5.2) and the model keeps the one
# with the smaller median CPU seconds per re-solve (iterations do not compare: a primal iteration costs 1.5-2.5x a
# dual one here). The choice changes no decision: both reach the same LP optimum (values agree to 1e-10, far inside the
# tie tolerance), and pruning only drops actions whose bounds are below the best value by PRUNE_TOL. Measured at
# lookahead 9 from random-trajectory states (CPU seconds per decision, dual / primal): crossing_traffic_10 23.0 / 7.4
# (dual re-solves take 5-12K iterations on 8.4K rows, primal 0.3-2.5K), navigation_10 20.3 / 3.6, game_of_life_10
# 11.9 / 37.8, sysadmin_10 2.0 / 14.3.
PROBE_SOLVES = 3
EXPLORE_FRACTION = 0.5
NO_TIME_LIMIT_MS = 10**9
# An action is pruned only when its dual bound is below the best LP value by more than this (relative to
# max(1, |best|)): far above GLOP's optimality tolerances, so a bound is never mistaken for a tie-breaking difference.
PRUNE_TOL = 1e-6
# A pruning floor handed to GLOP (objective_lower_limit) is lowered by this much more, relative to max(1, |floor|):
# GLOP stops once its dual objective is below the limit loosened by its solution_feasibility_tolerance (1e-6 relative).
FLOOR_SLACK = 1e-5
# ``GlopModel.solve`` status of a dual simplex re-solve stopped because its dual objective (an upper bound on the LP
# value) fell below the floor it was given.
BELOW_FLOOR = -1
# With ``reduce``, a decision solves on the whole LP (warm from the previous decision) when the support of its first
# actions' next-state distributions pins fewer than 1 - FULL_FRACTION of the columns, and otherwise on the LP without
# them (``planner.agents.vilp_support``); the last reduced LP is solved again while it covers the decision's columns
# and has at most 1 / REUSE_FRACTION times as many.
FULL_FRACTION = 0.95
REUSE_FRACTION = 0.8

INVARIANTS_OPTION = Option("invariants", bool, True,
                           "add the MDP's exactly-one / at-most-one invariants as LP constraints")
SIMPLEX_OPTION = Option("simplex", str, "auto",
                        "simplex algorithm of the re-solves: auto starts dual and switches to primal per model "
                        "when that is measured faster (see SIMPLEX_PARAMETERS in the module)",
                        choices=("auto", "dual", "primal"))
SOLVE_TIES_OPTION = Option("solve_ties", bool, False,
                           "solve the LP even when every first action has the same next-state distributions and "
                           "immediate reward (a pure tie; by default the action is drawn and the value not computed)")
PRUNE_OPTION = Option("prune", bool, True,
                       "skip first actions whose LP-duality bound is below the best LP value (exact: same argmax, "
                       "fewer solves); false solves every distinct first action")
SPLIT_TREE_OPTION = Option("split_tree", str, "greedy",
                           "context decomposition of the factors: greedy splits, or the split tree with the fewest "
                           "groups (smaller LPs, but GLOP stalls on some, e.g. sysadmin_inst_mdp__10 at lookahead 4)",
                           choices=SPLIT_TREES)
SHARE_MODELS_OPTION = Option("share_models", bool, True,
                             "reuse the layouts and LP arrays built by earlier agents of the same MDP object and "
                             "options in this process (planner.agents.vilp_cache; identical decisions, each agent "
                             "keeps its own GLOP solver)")
REDUCE_OPTION = Option("reduce", bool, True,
                       "solve each decision on the LP without the columns that its next-state distributions pin to "
                       "zero (exact: planner.agents.vilp_support); false solves the whole LP")
STOP_BOUNDS_OPTION = Option("stop_bounds", bool, True,
                            "solve through MathOpt's GLOP, which keeps the dual solution of a re-solve stopped at its "
                            "pruning floor, and prune every first action with it too (exact: same argmax; "
                            "planner.agents.vilp_mathopt)")
BEST_START_OPTION = Option("best_start", bool, True,
                           "solve through MathOpt's GLOP and start a dual simplex solve from the basis of the previous "
                           "decision's solves whose dual solution bounds its first action lowest, when that bound is "
                           "below the current basis' (planner.agents.vilp_mathopt)")
HOST_REWARDS_OPTION = Option("host_rewards", bool, True,
                             "read each reward term from a transition factor whose parents contain its own "
                             "(tighter; exact on one-variable MDPs); false gives the Lemma's separate reward factors")


class GlopModel:
    """A loaded GLOP model of one ``LPModel``; ``solve(mu1)`` re-solves with new slice-1 marginals.

    ``simplex``: "dual", "primal" or "auto" (the choice rule above); ``algorithm`` is the one the next re-solve uses.
    """

    def __init__(self, model: LPModel, simplex: str = "auto", stop_bounds: bool = False,
                 best_start: bool = False) -> None:
        self.model = model
        # with stop_bounds or best_start the model lives in MathOpt's GLOP (planner.agents.vilp_mathopt), else in
        # pywraplp's
        self.mathopt = MathOptGlop(model, best_start) if stop_bounds or best_start else None
        self.stop_bounds = stop_bounds
        self._reduced: np.ndarray | None = None   # MathOpt: reduced costs of the mu_1 columns at the last solve
        # MathOpt with stop_bounds: the dual objective of the last re-solve stopped at its floor (BELOW_FLOOR), else
        # None
        self.stop_objective: float | None = None
        if self.mathopt is None:
            helper = mbh.ModelBuilderHelper()
            helper.fill_model_from_sparse_data(model.col_lb, model.col_ub, model.objective, model.row_lb,
                                               model.row_ub, model.matrix)
            helper.set_maximize(True)
            self.solver = pywraplp.Solver.CreateSolver("GLOP")
            error = self.solver.LoadModelFromProto(mbh.to_mpmodel_proto(helper))
            if error:
                raise RuntimeError(f"GLOP rejected the VI LP model: {error}")
            self.mu_vars = [self.solver.variable(int(c)) for c in model.mu1]
        self._width = 0             # length of the mu_1 vectors given to ``solve``
        self.choosing = simplex == "auto"     # the auto rule has not settled yet: re-solves are being recorded
        self.algorithm = "dual" if self.choosing else simplex
        self.resolve_iterations: dict[str, list[int]] = {"dual": [], "primal": []}
        self.resolve_seconds: dict[str, list[float]] = {"dual": [], "primal": []}
        self.decisions = 0          # decisions that used this model (the agent counts them)
        self._parameters = ""
        self._set_algorithm(self.algorithm)

    def _set_parameters(self, text: str) -> None:
        if text != self._parameters and self.mathopt is None:
            if not self.solver.SetSolverSpecificParametersAsString(text):
                raise RuntimeError(f"GLOP rejected the parameters {text!r}")
            self._parameters = text

    def _set_algorithm(self, algorithm: str) -> None:
        self._set_parameters(SIMPLEX_PARAMETERS[algorithm])
        self.algorithm = algorithm

    def _choose_algorithm(self) -> None:
        """The ``auto`` rule, once per model: probe the primal simplex when the dual re-solves are nearly cold, then
        keep the one with the smaller median CPU seconds per re-solve."""
        dual, primal = self.resolve_iterations["dual"], self.resolve_iterations["primal"]
        if self.algorithm == "dual" and len(dual) == PROBE_SOLVES:
            if np.median(dual) > EXPLORE_FRACTION * self.model.n_rows:
                self._set_algorithm("primal")
            else:
                self.choosing = False
        elif self.algorithm == "primal" and len(primal) == PROBE_SOLVES:
            seconds = self.resolve_seconds
            if np.median(seconds["primal"]) >= np.median(seconds["dual"]):
                self._set_algorithm("dual")
            self.choosing = False

    def solve(self, mu1: np.ndarray, deadline: float | None, floor: float | None = None) -> tuple[int, float, int]:
        """Fix ``mu_1`` (sum of cardinalities,) and solve: ``(status, objective, simplex iterations)``.

        ``floor``: with the dual simplex, stop as soon as the dual objective (an upper bound on the LP value) is
        below ``floor``; the status is then ``BELOW_FLOOR`` and the objective NaN. The primal simplex ignores it."""
        self._width = mu1.size
        limit = NO_TIME_LIMIT_MS if deadline is None else max(1, int(1000 * (deadline - time.monotonic())))
        # while the auto rule probes the primal simplex, a solve with a floor keeps the dual simplex and its early stop
        algorithm = "dual" if self.choosing and self.algorithm == "primal" and floor is not None else self.algorithm
        floored = floor is not None and algorithm == "dual"
        start = time.process_time()
        if self.mathopt is not None:
            status, value, iterations = self._solve_mathopt(mu1, None if deadline is None else limit, algorithm,
                                                            floor if floored else None)
            seconds = time.process_time() - start
        else:
            for var, p in zip(self.mu_vars, mu1[self.model.mu1_index].tolist(), strict=True):
                var.SetBounds(p, p)
            self.solver.SetTimeLimit(limit)
            limit_text = f", objective_lower_limit: {float(floor)!r}" if floor is not None and floored else ""
            self._set_parameters(SIMPLEX_PARAMETERS[algorithm] + limit_text)
            status = self.solver.Solve()
            seconds = time.process_time() - start
            if floored and status == pywraplp.Solver.NOT_SOLVED and (deadline is None or time.monotonic() < deadline):
                status = BELOW_FLOOR
            value = self.solver.Objective().Value() if status == pywraplp.Solver.OPTIMAL else float("nan")
            iterations = int(self.solver.iterations())
        if self.choosing and self.decisions > 0 and status == pywraplp.Solver.OPTIMAL and algorithm == self.algorithm:
            self.resolve_iterations[self.algorithm].append(iterations)
            self.resolve_seconds[self.algorithm].append(seconds)
            self._choose_algorithm()
        return status, value, iterations

    def reduced_costs(self) -> np.ndarray:
        """Reduced costs (sum of cardinalities,) of the ``mu_1`` columns at the last optimal solve: the sensitivity of
        the LP value to their fixed values, valid as a dual bound for any other ``mu_1`` of the model's support (0 on
        the values a reduced model dropped)."""
        out = np.zeros(self._width)
        if self.mathopt is not None:
            if self._reduced is None:
                raise RuntimeError("no dual solution: the last solve neither reached OPTIMAL nor stopped at its floor")
            out[self.model.mu1_index] = self._reduced
        else:
            out[self.model.mu1_index] = [var.reduced_cost() for var in self.mu_vars]
        return out

    def _solve_mathopt(self, mu1: np.ndarray, limit_ms: int | None, algorithm: str,
                       floor: float | None) -> tuple[int, float, int]:
        """``solve`` through MathOpt: the status in pywraplp's codes (or ``BELOW_FLOOR``), the value (NaN unless
        OPTIMAL), the iterations; a stop at the floor keeps its dual objective (``stop_objective``) and reduced
        costs."""
        assert self.mathopt is not None
        outcome = self.mathopt.solve(mu1[self.model.mu1_index], limit_ms, SIMPLEX_PARAMETERS[algorithm], floor,
                                     self.decisions)
        self._reduced, self.stop_objective = outcome.reduced_costs, None
        if outcome.reason == MATHOPT_OPTIMAL:
            return pywraplp.Solver.OPTIMAL, outcome.objective, outcome.iterations
        if outcome.reason == MATHOPT_INFEASIBLE:
            return pywraplp.Solver.INFEASIBLE, float("nan"), outcome.iterations
        if floor is not None and outcome.reason in MATHOPT_STOPPED and outcome.limit != MATHOPT_TIME_LIMIT:
            if outcome.reduced_costs is not None and self.stop_bounds:
                self.stop_objective = outcome.objective
            return BELOW_FLOOR, float("nan"), outcome.iterations
        return pywraplp.Solver.NOT_SOLVED, float("nan"), outcome.iterations


class VILPAgent(Agent):
    """Argmax over first actions of the VI LP upper bound on the K-step expected reward."""

    name = "vilp"
    supports_intermediates = True   # deterministic ones, leaf=none (see ``__init__``)
    options = (SEED_OPTION, LOOKAHEAD_OPTION, INVARIANTS_OPTION, HOST_REWARDS_OPTION, SOLVE_TIES_OPTION, PRUNE_OPTION,
               SIMPLEX_OPTION, LEAF_OPTION, SPLIT_TREE_OPTION, SHARE_MODELS_OPTION, REDUCE_OPTION, STOP_BOUNDS_OPTION,
               BEST_START_OPTION)

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        stochastic = [name for name, kind in zip(mdp.intermediate_names, mdp.intermediate_kinds, strict=True)
                      if kind != "decomposition"]
        if stochastic or (mdp.intermediates and self.config["leaf"] != "none"):
            raise AgentError(f"agent vilp supports only deterministic intermediates with leaf=none; {mdp.name} has "
                             + (f"the stochastic intermediate {stochastic[0]}" if stochastic else
                                f"{mdp.n_intermediates} intermediates and leaf={self.config['leaf']}"))
        self._models: dict[tuple[int, bool, int], GlopModel] = {}
        self._layouts: dict[tuple[bool, int], Layout] = {}
        self._arrays: dict[tuple[int, bool, int], LPModel] = {}
        self._maps: dict[tuple[bool, int], SupportMaps] = {}
        # per (lookahead, invariants, steps_after): the kept columns and the GLOP model of the last reduced LP
        self._reduced: dict[tuple[int, bool, int], tuple[np.ndarray, GlopModel]] = {}
        self.leaf = leaf_for(self.config["leaf"], mdp)
        self.last_values = np.full(mdp.n_actions, np.nan)
        self.last_bounds = np.full(mdp.n_actions, np.inf)
        self._previous_action: int | None = None

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._previous_action = None

    # ------------------------------------------------------------------ per-state quantities
    def next_marginals(self, state: np.ndarray) -> np.ndarray:
        """``P(x'_v = x | state, a)`` for every flat action: (N_a, sum of cardinalities), variables in order."""
        blocks = []
        if self.mdp.intermediates:
            ext = self._extended(state)
            for tr in self.mdp.transitions:
                blocks.append(tr.table[tuple(ext[:, p] for p in tr.parents) + (tr.action_class,)])
            return np.concatenate(blocks, axis=1)
        for tr in self.mdp.transitions:
            rows = tr.table[tuple(int(state[p]) for p in tr.parents)]
            blocks.append(rows[tr.action_class])
        return np.concatenate(blocks, axis=1)

    def immediate_rewards(self, state: np.ndarray, terms: tuple[RewardTerm, ...] | None = None) -> np.ndarray:
        """``R(state, a)`` for every flat action (or the sum of ``terms`` instead of the reward): (N_a,)."""
        total = np.zeros(self.mdp.n_actions)
        if self.mdp.intermediates:
            ext = self._extended(state)
            for term in self.mdp.rewards if terms is None else terms:
                total += term.table[tuple(ext[:, p] for p in term.parents) + (term.action_class,)]
            return total
        for term in self.mdp.rewards if terms is None else terms:
            total += term.table[tuple(int(state[p]) for p in term.parents)][term.action_class]
        return total

    def _extended(self, state: np.ndarray) -> np.ndarray:
        """The extended state (N_a, n + m) of ``state`` (n,) under every flat action."""
        n_a = self.mdp.n_actions
        return self.mdp.extend_states(np.repeat(np.asarray(state)[None], n_a, axis=0), np.arange(n_a))

    def satisfies_invariants(self, state: np.ndarray) -> bool:
        """Whether ``state`` (n,) respects every exactly-one / at-most-one group of the MDP."""
        for inv in self.mdp.invariants:
            count = int(np.sum(state[list(inv.members)] == 1))
            if count > 1 or (inv.kind == "exactly_one" and count != 1):
                return False
        return True

    def lp_model(self, lookahead: int, invariants: bool, steps_after: int = 0) -> LPModel:
        """The LP arrays for ``lookahead`` >= 2 decisions, with the leaf value of ``steps_after`` steps at its last
        slice (if the agent has a leaf; the leaf changes with the steps left, so only the latest leaf's models are
        kept)."""
        steps_after = steps_after if self.leaf is not None else 0
        key = (lookahead, invariants, steps_after)
        if key not in self._arrays:
            if steps_after:
                by_model: tuple[dict[tuple[int, bool, int], Any], ...] = (self._models, self._arrays, self._reduced)
                for cache in by_model:
                    for model_key in [k for k in cache if k[2] and k[2] != steps_after]:
                        del cache[model_key]
                by_layout: tuple[dict[tuple[bool, int], Any], ...] = (self._layouts, self._maps)
                for layout_cache in by_layout:
                    for layout_key in [k for k in layout_cache if k[1] and k[1] != steps_after]:
                        del layout_cache[layout_key]
            layout = self.layout(invariants, steps_after)
            self._arrays[key] = self._shared(steps_after, ("model", *self._shape(invariants), lookahead),
                                             lambda: build_model(self.mdp, layout, lookahead))
        return self._arrays[key]

    def _shared(self, steps_after: int, key: tuple[Any, ...], build: Callable[[], T]) -> T:
        """``build()``, through the process's cache of layouts and LP arrays (``vilp_cache``) under ``key`` when models
        are shared and carry no leaf terms."""
        if self.config["share_models"] and not steps_after:
            return SHARED.get(self.mdp, key, build)
        return build()

    def _shape(self, invariants: bool) -> tuple[bool, bool, str]:
        return invariants, self.config["host_rewards"], self.config["split_tree"]

    def layout(self, invariants: bool, steps_after: int) -> Layout:
        """The factors of the LP slices (shared like the LP arrays)."""
        if (invariants, steps_after) not in self._layouts:
            final = self.leaf.final_rewards(steps_after) if self.leaf is not None and steps_after else ()
            self._layouts[(invariants, steps_after)] = self._shared(
                steps_after, ("layout", *self._shape(invariants)),
                lambda: build_layout(self.mdp, invariants=invariants, host_rewards=self.config["host_rewards"],
                                     final_terms=final, tree=self.config["split_tree"]))
        return self._layouts[(invariants, steps_after)]

    def glop_model(self, lookahead: int, invariants: bool, steps_after: int = 0) -> GlopModel:
        """The GLOP model of the whole LP (``lp_model``), loaded once and re-solved warm from decision to decision."""
        steps_after = steps_after if self.leaf is not None else 0
        key = (lookahead, invariants, steps_after)
        model = self.lp_model(lookahead, invariants, steps_after)
        if key not in self._models:
            self._models[key] = GlopModel(model, self.config["simplex"], self.config["stop_bounds"],
                                           self.config["best_start"])
        return self._models[key]

    def decision_model(self, lookahead: int, invariants: bool, steps_after: int, next_marginals: np.ndarray,
                       log: dict[str, Any]) -> GlopModel:
        """The GLOP model a decision solves on, for first actions whose ``mu_1`` are the rows of ``next_marginals``
        (k, sum of cardinalities): the whole LP (``glop_model``), or with ``reduce`` the LP without the columns
        their support pins to zero when that drops more than ``1 - FULL_FRACTION`` of them; the last reduced model
        is solved again (warm) while its columns cover the new ones and are at most ``1 / REUSE_FRACTION`` times as
        many."""
        steps_after = steps_after if self.leaf is not None else 0
        if not self.config["reduce"]:
            return self.glop_model(lookahead, invariants, steps_after)
        key = (lookahead, invariants, steps_after)
        model = self.lp_model(lookahead, invariants, steps_after)
        if (invariants, steps_after) not in self._maps:
            layout = self.layout(invariants, steps_after)
            self._maps[(invariants, steps_after)] = self._shared(
                steps_after, ("support", *self._shape(invariants)), lambda: support_maps(self.mdp, layout))
        alive = alive_columns(self._maps[(invariants, steps_after)], model, np.any(next_marginals > 0, axis=0))
        kept = int(alive.sum())
        if kept > FULL_FRACTION * alive.size:
            return self.glop_model(lookahead, invariants, steps_after)
        log["reduced"] = True
        last = self._reduced.get(key)
        if last is not None and not np.any(alive & ~last[0]) and kept >= REUSE_FRACTION * int(last[0].sum()):
            return last[1]
        glop = GlopModel(reduced_model(model, alive), self.config["simplex"],
                         self.config["stop_bounds"], self.config["best_start"])
        self._reduced[key] = (alive, glop)
        return glop

    # ------------------------------------------------------------------ decision
    def lp_values(self, state: np.ndarray, steps: int, deadline: float | None = None, skip_ties: bool = False,
                  prune: bool = False, steps_after: int = 0) -> tuple[np.ndarray, dict[str, float | int | str | bool]]:
        """LP value (N_a,) of every first action (NaN where no LP solve finished or the action was pruned) and the
        solve log; ``self.last_bounds`` (N_a,) gets the dual bounds (the value where solved, inf where unknown).

        First actions with identical next-state distributions and immediate reward share one solve; with
        ``skip_ties``, nothing is solved when they are all identical (``log["skipped"]`` is set, values are NaN); with
        ``prune``, actions whose dual bound falls below the best value are not solved (``log["pruned"]``).
        """
        rewards = self.immediate_rewards(state)
        n_actions = self.mdp.n_actions
        self.last_bounds = np.full(n_actions, np.inf)
        # counters (int) and flags (bool) of this decision: Any, so that the counters can be incremented in place
        log: dict[str, Any] = {"lookahead": steps, "solves": 0, "simplex_iterations": 0, "failed_solves": 0,
                               "invariants_dropped": False, "deadline_hit": False, "pruned": 0, "stopped_at_floor": 0,
                               "reduced": False}
        steps_after = steps_after if self.leaf is not None else 0
        if steps == 1:
            if self.leaf is not None and steps_after:
                rewards = rewards + self.immediate_rewards(state, self.leaf.final_rewards(steps_after))
            self.last_bounds = rewards.copy()
            return rewards, log
        use_inv = bool(self.config["invariants"] and self.mdp.invariants)
        if use_inv and not self.satisfies_invariants(state):
            use_inv = False
            log["invariants_dropped"] = True
        marginals = self.next_marginals(state)
        _, first, inverse = np.unique(np.column_stack([marginals, rewards]), axis=0, return_index=True,
                                      return_inverse=True)
        inverse = inverse.ravel()
        if len(first) == 1 and skip_ties:
            whole = self.lp_model(steps, use_inv, steps_after)
            log["lp_columns"], log["lp_rows"] = whole.n_cols, whole.n_rows
            log["skipped"] = "every first action has the same LP"
            return np.full(n_actions, np.nan), log
        primary = self.decision_model(steps, use_inv, steps_after, marginals[first], log)
        used = {id(primary): primary}                 # the models this decision solved on
        log["lp_columns"], log["lp_rows"] = primary.model.n_cols, primary.model.n_rows
        unique_values = np.full(len(first), np.nan)
        bounds = np.full(len(first), np.inf)
        pending = list(np.argsort(first))      # unique actions in index order: noop first
        if self.legal_now is not None:         # only the unique actions with a legal member are solved
            with_legal = np.bincount(inverse, self.legal_now, len(first)) > 0
            pending = [k for k in pending if with_legal[k]]
        if prune and self._previous_action is not None and int(inverse[self._previous_action]) in pending:
            # the previous decision's action usually stays good, and a good first value prunes the most
            lead = int(inverse[self._previous_action])
            pending.remove(lead)
            pending.insert(0, lead)
        while pending:
            solved = np.isfinite(unique_values)
            if deadline is not None and time.monotonic() >= deadline:
                log["deadline_hit"] = True
                break
            best = float(np.nanmax(unique_values)) if solved.any() else -np.inf
            if prune and solved.any():
                kept = [k for k in pending if bounds[k] >= best - PRUNE_TOL * max(1.0, abs(best))]
                log["pruned"] += int(np.isin(inverse, np.setdiff1d(pending, kept)).sum())
                pending = kept
                if not pending:
                    break
                pending.sort(key=lambda k: (-bounds[k], first[k]))
            k = pending.pop(0)
            a = int(first[k])
            # With pruning, a solve may stop once its bound is below the best value: it cannot be the argmax.
            prune_at = best - PRUNE_TOL * max(1.0, abs(best)) if prune and solved.any() else None
            floor = None if prune_at is None else \
                prune_at - rewards[a] - FLOOR_SLACK * max(1.0, abs(prune_at - rewards[a]))
            model = primary
            status, value, iters = model.solve(marginals[a], deadline, floor)
            log["solves"] += 1
            log["simplex_iterations"] += iters
            if status == pywraplp.Solver.INFEASIBLE and use_inv:
                log["invariants_dropped"] = True
                model = self.decision_model(steps, False, steps_after, marginals[first], log)
                used[id(model)] = model
                status, value, iters = model.solve(marginals[a], deadline, floor)
                log["solves"] += 1
                log["simplex_iterations"] += iters
            if status == BELOW_FLOOR and prune_at is not None:
                bounds[k] = min(bounds[k], prune_at)
                if model.stop_objective is not None:     # stop_bounds: the stopped dual bounds every action
                    bounds = np.minimum(bounds, model.stop_objective + rewards[first]
                                        + (marginals[first] - marginals[a]) @ model.reduced_costs())
                log["pruned"] += int(np.sum(inverse == k))
                log["stopped_at_floor"] += 1
                continue
            if status != pywraplp.Solver.OPTIMAL:
                log["failed_solves"] += 1
                log["last_failure_status"] = int(status)
                continue
            unique_values[k] = value + rewards[a]
            if prune:
                dual = (unique_values[k] + (rewards[first] - rewards[a])
                        + (marginals[first] - marginals[a]) @ model.reduced_costs())
                bounds = np.minimum(bounds, dual)
            bounds[k] = unique_values[k]
        for model in used.values():
            model.decisions += 1
        self.last_bounds = bounds[inverse]
        return unique_values[inverse], log

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        values, log = self.lp_values(state, steps, deadline, skip_ties=not self.config["solve_ties"],
                                     prune=self.config["prune"], steps_after=steps_left - steps)
        self.last_values = values
        solved = np.isfinite(values)
        if "skipped" in log:
            return Diagnostics(action=self.break_tie(np.zeros(self.mdp.n_actions)), value=None, iterations=0,
                               converged=True, extra=log)
        if solved.any():
            scores = np.where(solved, values, -np.inf)
            action = self.break_tie(scores)
            value = float(values[action])
        else:
            log["lp_fallback"] = "no LP solve finished: immediate reward R(s, a)"
            scores = self.immediate_rewards(state)
            action = self.break_tie(scores)
            value = float(scores[action])
        self._previous_action = action
        # every first action solved or pruned by its bound, none failed
        settled = solved | (self.last_bounds < np.max(np.where(solved, values, -np.inf)))
        if self.legal_now is not None:
            settled |= ~self.legal_now
        converged = bool(settled.all() and log["failed_solves"] == 0)
        return Diagnostics(action=action, value=value, iterations=int(log["simplex_iterations"]),
                           converged=converged, extra=log)
