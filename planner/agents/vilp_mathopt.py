"""The VI LP in GLOP through OR-Tools' MathOpt core solver (option ``stop_bounds`` of ``planner.agents.vilp``).

Same GLOP, parameters and warm starts as the ``pywraplp`` model (the model stays loaded and a re-solve changes only
the bounds of the ``mu_1`` columns), but a dual simplex re-solve that stopped at its ``objective_lower_limit`` still
returns its dual solution: it is dual feasible (the dual simplex keeps dual feasibility), so its objective bounds the
LP value of the stopped first action and, with its reduced costs of the ``mu_1`` columns, that of every other first
action (weak duality, as for an optimal dual). ``pywraplp`` reports no solution after such a stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OR-Tools and its protobuf runtime ship no type hints for these protobuf and pybind modules
from google.protobuf import text_format  # type: ignore[import-untyped]
from ortools.math_opt import (  # type: ignore[import-untyped]
    callback_pb2,
    model_parameters_pb2,
    model_pb2,
    model_update_pb2,
    parameters_pb2,
    result_pb2,
    solution_pb2,
)
from ortools.math_opt.core.python import solver as core  # type: ignore[import-untyped]

from planner.agents.vilp_model import LPModel

OPTIMAL = result_pb2.TERMINATION_REASON_OPTIMAL
INFEASIBLE = result_pb2.TERMINATION_REASON_INFEASIBLE
# GLOP's stop at objective_lower_limit: a dual feasible, primal infeasible basis ("feasible" refers to the dual here)
STOPPED = (result_pb2.TERMINATION_REASON_FEASIBLE, result_pb2.TERMINATION_REASON_NO_SOLUTION_FOUND)
TIME_LIMIT = result_pb2.LIMIT_TIME
# best_start keeps the dual solutions of the solves of this decision and the previous one (the first solve of a
# decision starts from the one that bounds its first action lowest), at most KEPT_SOLUTIONS of them
KEPT_DECISIONS = 2
KEPT_SOLUTIONS = 64
# one kept dual solution: (decision, objective, reduced costs (len(mu1),), mu (len(mu1),), basis)
Kept = tuple[int, float, np.ndarray, np.ndarray, solution_pb2.BasisProto]


@dataclass(frozen=True)
class Outcome:
    """One solve: MathOpt's termination ``reason`` and ``limit``, the objective (the primal value when optimal, the
    dual objective of a stopped dual simplex, else NaN), simplex ``iterations`` and the reduced costs (len(mu1),) of
    the ``mu_1`` columns (None without a dual solution)."""

    reason: int
    limit: int
    objective: float
    iterations: int
    reduced_costs: np.ndarray | None


def model_proto(model: LPModel) -> model_pb2.ModelProto:
    """``model`` as a maximizing MathOpt ``ModelProto`` (variables = columns, linear constraints = rows, in order)."""
    proto = model_pb2.ModelProto()
    proto.variables.ids.extend(range(model.n_cols))
    proto.variables.lower_bounds.extend(model.col_lb.tolist())
    proto.variables.upper_bounds.extend(model.col_ub.tolist())
    proto.variables.integers.extend([False] * model.n_cols)
    proto.objective.maximize = True
    nonzero = np.flatnonzero(model.objective)
    proto.objective.linear_coefficients.ids.extend(nonzero.tolist())
    proto.objective.linear_coefficients.values.extend(model.objective[nonzero].tolist())
    proto.linear_constraints.ids.extend(range(model.n_rows))
    proto.linear_constraints.lower_bounds.extend(model.row_lb.tolist())
    proto.linear_constraints.upper_bounds.extend(model.row_ub.tolist())
    coo = model.matrix.tocoo()
    order = np.lexsort((coo.col, coo.row))            # MathOpt wants the entries row-major, sorted
    proto.linear_constraint_matrix.row_ids.extend(coo.row[order].tolist())
    proto.linear_constraint_matrix.column_ids.extend(coo.col[order].tolist())
    proto.linear_constraint_matrix.coefficients.extend(coo.data[order].tolist())
    return proto


class MathOptGlop:
    """``model`` loaded into an incremental MathOpt GLOP solver; ``solve`` fixes ``mu_1`` and re-solves warm."""

    def __init__(self, model: LPModel, best_start: bool = False) -> None:
        self.model = model
        # best_start: the dual solutions of the last KEPT_DECISIONS decisions' solves, (decision, objective, reduced
        # costs (len(mu1),), mu (len(mu1),), basis), and the one of the current basis (None: not kept)
        self.best_start = best_start
        self.kept: list[Kept] = []
        self._current: Kept | None = None
        self._decision = -1                   # the decision of the last solve
        self.solver = core.new(parameters_pb2.SOLVER_TYPE_GLOP, model_proto(model),
                               parameters_pb2.SolverInitializerProto())
        self._filters = model_parameters_pb2.ModelSolveParametersProto()
        self._filters.variable_values_filter.filter_by_ids = True     # no primal values are read
        self._filters.dual_values_filter.filter_by_ids = True
        self._filters.reduced_costs_filter.filter_by_ids = True
        self._filters.reduced_costs_filter.filtered_ids.extend(model.mu1.tolist())
        self._callbacks = callback_pb2.CallbackRegistrationProto()

    def start_for(self, mu: np.ndarray) -> int | None:
        """The kept dual solution whose dual objective at ``mu`` (len(mu1),) is the smallest (the tightest bound on
        the LP value, and a dual simplex start closest to it), or None when that is the current basis."""
        if not self.kept:
            return None
        bounds = [objective + float(reduced @ (mu - used)) for _, objective, reduced, used, _ in self.kept]
        best = int(np.argmin(bounds))
        return None if self.kept[best] is self._current else best

    def solve(self, mu: np.ndarray, limit_ms: int | None, glop_text: str, floor: float | None,
              decision: int = 0) -> Outcome:
        """Fix the ``mu_1`` columns to ``mu`` (len(mu1),) and solve with GLOP's parameters ``glop_text`` (text format,
        as ``pywraplp`` is given them: ``vilp.SIMPLEX_PARAMETERS``), within ``limit_ms`` (None: no limit), stopping a
        dual simplex once its objective is below ``floor``.

        With ``best_start`` a dual simplex starts from the basis of ``start_for(mu)`` when that was kept from an
        earlier decision, or from any solve for the first solve of ``decision`` (else warm from the last solve), and
        the dual solution it ends with is kept for ``decision`` (those of decisions before ``decision -
        KEPT_DECISIONS + 1`` are dropped)."""
        parameters = parameters_pb2.SolveParametersProto()
        text_format.Merge(glop_text, parameters.glop)
        dual = parameters.glop.use_dual_simplex
        self.kept = [k for k in self.kept if k[0] > decision - KEPT_DECISIONS]
        self.kept = self.kept[-KEPT_SOLUTIONS:]
        start = self.start_for(mu) if self.best_start and dual else None
        if start is not None and self.kept[start][0] == decision and decision == self._decision:
            # a basis of this decision's own solves: a solve from a given basis pays a refactorization and fresh
            # pricing norms (50-75 ms on sysadmin_10 at lookahead 9), more than the 65-200 iterations of such a
            # re-solve warm from the last one
            start = None
        self._decision = decision
        filters = self._filters
        if start is not None:
            filters = model_parameters_pb2.ModelSolveParametersProto()
            filters.CopyFrom(self._filters)
            filters.initial_basis.CopyFrom(self.kept[start][4])
        update = model_update_pb2.ModelUpdateProto()
        ids, values = self.model.mu1.tolist(), mu.tolist()
        update.variable_updates.lower_bounds.ids.extend(ids)
        update.variable_updates.lower_bounds.values.extend(values)
        update.variable_updates.upper_bounds.ids.extend(ids)
        update.variable_updates.upper_bounds.values.extend(values)
        if not self.solver.update(update):
            raise RuntimeError("MathOpt's GLOP refused a bound update of the VI LP")
        if floor is not None:
            parameters.glop.objective_lower_limit = float(floor)
        if limit_ms is not None:
            parameters.time_limit.FromMilliseconds(limit_ms)
        result = self.solver.solve(parameters, filters, None, self._callbacks, None, None)
        self._current = None
        reason, limit = result.termination.reason, result.termination.limit
        objective, reduced = float("nan"), None
        if result.solutions and result.solutions[0].HasField("dual_solution"):
            solution = result.solutions[0].dual_solution
            if reason == OPTIMAL or (floor is not None and reason in STOPPED
                                     and solution.feasibility_status == solution_pb2.SOLUTION_STATUS_FEASIBLE):
                by_id = dict(zip(solution.reduced_costs.ids, solution.reduced_costs.values, strict=True))
                reduced = np.array([by_id[i] for i in ids])
                objective = (result.solutions[0].primal_solution.objective_value if reason == OPTIMAL
                             else solution.objective_value)
                if self.best_start and result.solutions[0].HasField("basis"):
                    self._current = (decision, objective, reduced, mu.copy(), result.solutions[0].basis)
                    self.kept.append(self._current)
        return Outcome(reason, limit, objective, int(result.solve_stats.simplex_iterations), reduced)
