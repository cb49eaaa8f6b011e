"""VI LP planner: the local-polytope LP of the paper's additive-limit Lemma, solved with OR-Tools GLOP.

For every first action a0 the LP value ``LP(a0) = R(s, a0) + max E[sum_{1<=t<K} R(s_t, a_t)]`` over the local
polytope (``planner.agents.vilp_model`` documents the variables and constraints) upper-bounds the optimal expected
K-step reward ``Q*_K(s, a0)``; the agent plays the argmax (ties broken by ``break_tie``).

One GLOP model per (lookahead, invariants) is built once from sparse arrays (``fill_model_from_sparse_data`` ->
``MPModelProto`` -> ``pywraplp.Solver.LoadModelFromProto``) and kept: a decision only changes the bounds of the
slice-1 singleton marginals (the exact next-state distributions under (s, a0)), so GLOP re-solves warm from its last
basis. First actions with the same next-state distributions and immediate reward share one solve; when all of them
are the same (e.g. crossing_traffic once the robot is gone) the choice is a pure tie and no LP is solved
(``Diagnostics.value`` is None, ``extra["skipped"]`` says why) unless ``solve_ties`` is set.

Failures never crash a decision: when the invariant model is infeasible for an action (a state outside the reachable
set can break an invariant) that action is re-solved without invariants; an action whose LP still does not reach
OPTIMAL (or that the deadline cut off) gets no LP value, and if no action has one the agent falls back to the
immediate reward R(s, a). ``Diagnostics.extra`` records every such event.

Deadline: first actions are solved in index order (noop first); the first solve of a decision always runs to the
end, later ones get the remaining time as GLOP's time limit, and no new solve starts once the deadline has passed.
"""

from __future__ import annotations

import time

import numpy as np
from ortools.linear_solver import pywraplp
from ortools.linear_solver.python import model_builder_helper as mbh

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, Diagnostics, Option
from planner.agents.vilp_factors import Layout, build_layout
from planner.agents.vilp_model import LPModel, build_model
from planner.mdp import FactoredMDP

# Without presolve GLOP keeps its basis when only bounds change, and the dual simplex re-optimizes from it in a few
# dozen iterations (measured on sysadmin_inst_mdp__1, lookahead 9: ~20 iterations per re-solve instead of ~450 cold).
# Maros' initial basis cuts the cold solve (navigation_inst_mdp__10, lookahead 9: 11.6 s CPU instead of 31.8 s).
GLOP_PARAMETERS = "use_preprocessing: false, use_dual_simplex: true, initial_basis: MAROS"
NO_TIME_LIMIT_MS = 10**9

INVARIANTS_OPTION = Option("invariants", bool, True,
                           "add the MDP's exactly-one / at-most-one invariants as LP constraints")
SOLVE_TIES_OPTION = Option("solve_ties", bool, False,
                           "solve the LP even when every first action has the same next-state distributions and "
                           "immediate reward (a pure tie; by default the action is drawn and the value not computed)")
HOST_REWARDS_OPTION = Option("host_rewards", bool, True,
                             "read each reward term from a transition factor whose parents contain its own "
                             "(tighter; exact on one-variable MDPs); false gives the Lemma's separate reward factors")


class GlopModel:
    """A loaded GLOP model of one ``LPModel``; ``solve(mu1)`` re-solves with new slice-1 marginals."""

    def __init__(self, model: LPModel) -> None:
        helper = mbh.ModelBuilderHelper()
        helper.fill_model_from_sparse_data(model.col_lb, model.col_ub, model.objective, model.row_lb, model.row_ub,
                                           model.matrix)
        helper.set_maximize(True)
        self.solver = pywraplp.Solver.CreateSolver("GLOP")
        error = self.solver.LoadModelFromProto(mbh.to_mpmodel_proto(helper))
        if error:
            raise RuntimeError(f"GLOP rejected the VI LP model: {error}")
        if not self.solver.SetSolverSpecificParametersAsString(GLOP_PARAMETERS):
            raise RuntimeError(f"GLOP rejected the parameters {GLOP_PARAMETERS!r}")
        self.model = model
        self.mu_vars = [self.solver.variable(int(c)) for c in model.mu1]

    def solve(self, mu1: np.ndarray, deadline: float | None) -> tuple[int, float, int]:
        """Fix ``mu_1`` (sum of cardinalities,) and solve: ``(status, objective, simplex iterations)``."""
        for var, p in zip(self.mu_vars, mu1.tolist()):
            var.SetBounds(p, p)
        limit = NO_TIME_LIMIT_MS if deadline is None else max(1, int(1000 * (deadline - time.monotonic())))
        self.solver.SetTimeLimit(limit)
        status = self.solver.Solve()
        value = self.solver.Objective().Value() if status == pywraplp.Solver.OPTIMAL else float("nan")
        return status, value, int(self.solver.iterations())


class VILPAgent(Agent):
    """Argmax over first actions of the VI LP upper bound on the K-step expected reward."""

    name = "vilp"
    options = (SEED_OPTION, LOOKAHEAD_OPTION, INVARIANTS_OPTION, HOST_REWARDS_OPTION, SOLVE_TIES_OPTION)

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        self._models: dict[tuple[int, bool], GlopModel] = {}
        self._layouts: dict[bool, Layout] = {}
        self.last_values = np.full(mdp.n_actions, np.nan)

    # ------------------------------------------------------------------ per-state quantities
    def next_marginals(self, state: np.ndarray) -> np.ndarray:
        """``P(x'_v = x | state, a)`` for every flat action: (N_a, sum of cardinalities), variables in order."""
        blocks = []
        for tr in self.mdp.transitions:
            rows = tr.table[tuple(int(state[p]) for p in tr.parents)]
            blocks.append(rows[tr.action_class])
        return np.concatenate(blocks, axis=1)

    def immediate_rewards(self, state: np.ndarray) -> np.ndarray:
        """``R(state, a)`` for every flat action: (N_a,)."""
        total = np.zeros(self.mdp.n_actions)
        for term in self.mdp.rewards:
            total += term.table[tuple(int(state[p]) for p in term.parents)][term.action_class]
        return total

    def satisfies_invariants(self, state: np.ndarray) -> bool:
        """Whether ``state`` (n,) respects every exactly-one / at-most-one group of the MDP."""
        for inv in self.mdp.invariants:
            count = int(np.sum(state[list(inv.members)] == 1))
            if count > 1 or (inv.kind == "exactly_one" and count != 1):
                return False
        return True

    def glop_model(self, lookahead: int, invariants: bool) -> GlopModel:
        """The cached GLOP model for ``lookahead`` >= 2 decisions."""
        key = (lookahead, invariants)
        if key not in self._models:
            if invariants not in self._layouts:
                self._layouts[invariants] = build_layout(self.mdp, invariants=invariants,
                                                         host_rewards=self.config["host_rewards"])
            self._models[key] = GlopModel(build_model(self.mdp, self._layouts[invariants], lookahead))
        return self._models[key]

    # ------------------------------------------------------------------ decision
    def lp_values(self, state: np.ndarray, steps: int, deadline: float | None = None,
                  skip_ties: bool = False) -> tuple[np.ndarray, dict[str, float | int | str | bool]]:
        """LP value (N_a,) of every first action (NaN where no LP solve finished) and the solve log.

        First actions with identical next-state distributions and immediate reward share one solve; with
        ``skip_ties``, nothing is solved when they are all identical (``log["skipped"]`` is set, values are NaN).
        """
        rewards = self.immediate_rewards(state)
        log: dict[str, float | int | str | bool] = {"lookahead": steps, "solves": 0, "simplex_iterations": 0,
                                                    "failed_solves": 0, "invariants_dropped": False,
                                                    "deadline_hit": False}
        if steps == 1:
            return rewards, log
        use_inv = bool(self.config["invariants"] and self.mdp.invariants)
        if use_inv and not self.satisfies_invariants(state):
            use_inv = False
            log["invariants_dropped"] = True
        marginals = self.next_marginals(state)
        _, first, inverse = np.unique(np.column_stack([marginals, rewards]), axis=0, return_index=True,
                                               return_inverse=True)
        primary = self.glop_model(steps, use_inv)
        log["lp_columns"], log["lp_rows"] = primary.model.n_cols, primary.model.n_rows
        if len(first) == 1 and skip_ties:
            log["skipped"] = "every first action has the same LP"
            return np.full(self.mdp.n_actions, np.nan), log
        unique_values = np.full(len(first), np.nan)
        for k in np.argsort(first):
            if deadline is not None and time.monotonic() >= deadline and np.isfinite(unique_values).any():
                log["deadline_hit"] = True
                break
            a = int(first[k])
            # The first solve of a decision is never cut off, so there is always an LP-based action.
            limit = deadline if np.isfinite(unique_values).any() else None
            status, value, iters = primary.solve(marginals[a], limit)
            log["solves"] += 1
            log["simplex_iterations"] += iters
            if status == pywraplp.Solver.INFEASIBLE and use_inv:
                log["invariants_dropped"] = True
                status, value, iters = self.glop_model(steps, False).solve(marginals[a], limit)
                log["solves"] += 1
                log["simplex_iterations"] += iters
            if status != pywraplp.Solver.OPTIMAL:
                log["failed_solves"] += 1
                log["last_failure_status"] = int(status)
                continue
            unique_values[k] = value + rewards[a]
        return unique_values[inverse.ravel()], log

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        values, log = self.lp_values(state, steps, deadline, skip_ties=not self.config["solve_ties"])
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
            log["fallback"] = "no LP solve finished: immediate reward R(s, a)"
            scores = self.immediate_rewards(state)
            action = self.break_tie(scores)
            value = float(scores[action])
        converged = bool(solved.all() and log["failed_solves"] == 0)
        return Diagnostics(action=action, value=value, iterations=int(log["simplex_iterations"]),
                           converged=converged, extra=log)
