"""VI CVX: the concave planning bound F^_{lambda=1} of the paper (Eq. "concave_var_problem_factored") for the
synthetic MDPs of ``planner.paper.synthetic``, solved with cvxpy and Clarabel's exponential cone (the optional
``paper`` extra: ``pip install 'ippc-planner[paper]'``).

Over the local polytope (pseudo-marginals ``tau_{t,i}(x_pa, a, x'_i)`` of every entity's factor, singletons
``mu_t(x_j)`` and one action marginal ``nu_t`` per slice, all consistent; ``mu_1`` the observed state), with the
concave entropy ``sum_{t,i} H(x'_i | x_pa, a)`` and the pure-planning evidence ``mu_T(x_0 = 0) = 1``,

    F^ = max  sum_{t,i} <log P(x'_i | x_pa, a)>_tau + H_tau(x'_i | x_pa, a)
       = max -sum_{t,i} KL(tau_{t,i}(x_pa, a, .) || tau_{t,i}(x_pa, a) P(. | x_pa, a)),

an upper bound of ``log max_pi P(goal)`` (the local polytope contains the marginal polytope and the summed
conditional entropies bound the joint one). Each term is ``-rel_entr(tau, tau_m * P)``, jointly concave; the
problem is built once per shape with the dynamics, the initial state and the first action as parameters (DPP), so a
solve only re-canonicalizes parameters. ``bound`` returns the value with a_1 fixed to each action (the agent-style
protocol of VI LP); their maximum is the bound.
"""

from __future__ import annotations

import numpy as np

from planner.paper.synthetic import SyntheticMDP

# Zero probabilities (H_MDP near 0) sit on the boundary of the exponential cone, where Clarabel can fail; raising
# them to a floor can only raise the bound, so it stays an upper bound of the exact utility. A failed solve is
# retried with the next floor.
PROBABILITY_FLOORS = (1e-12, 1e-9, 1e-6)
INSTALL_HINT = "VI CVX needs cvxpy with the Clarabel solver: pip install 'ippc-planner[paper]'"


def available() -> bool:
    """Whether cvxpy and Clarabel are installed."""
    try:
        import clarabel  # noqa: F401
        import cvxpy  # noqa: F401
    except ImportError:
        return False
    return True


class ConcaveBound:
    """The parametrized concave program for synthetic MDPs of ``n_entities`` entities, ``horizon`` states and
    ``n_actions`` actions (ring parents ``(i, i+1)``)."""

    def __init__(self, n_entities: int, horizon: int, n_actions: int) -> None:
        try:
            import cvxpy as cp
        except ImportError as exc:
            raise RuntimeError(INSTALL_HINT) from exc
        self.shape = (n_entities, horizon, n_actions)
        rows = 4 * n_actions                                   # (x_pa0, x_pa1, a) in C order
        digits = np.indices((2, 2, n_actions)).reshape(3, rows)
        first_parent = np.eye(2)[digits[0]].T                  # (2, rows): sums the rows with x_pa0 = v
        second_parent = np.eye(2)[digits[1]].T
        action = np.eye(n_actions)[digits[2]].T                # (N_a, rows)
        self.dynamics = [cp.Parameter((rows, 2), nonneg=True) for _ in range(n_entities)]
        self.init = [cp.Parameter(2, nonneg=True) for _ in range(n_entities)]
        self.first = cp.Parameter(n_actions, nonneg=True)
        mu = [[cp.Variable(2, nonneg=True) for _ in range(n_entities)] for _ in range(horizon)]
        nu = [cp.Variable(n_actions, nonneg=True) for _ in range(horizon - 1)]
        constraints = [mu[0][j] == self.init[j] for j in range(n_entities)]
        constraints += [nu[0] == self.first, mu[horizon - 1][0][0] == 1.0]
        objective = 0
        for t in range(horizon - 1):
            for i in range(n_entities):
                tau = cp.Variable((rows, 2), nonneg=True)
                joint = cp.sum(tau, axis=1)                                      # tau(x_pa, a)
                constraints += [cp.sum(tau, axis=0) == mu[t + 1][i],
                                first_parent @ joint == mu[t][i],
                                second_parent @ joint == mu[t][(i + 1) % n_entities],
                                action @ joint == nu[t]]
                spread = cp.reshape(joint, (rows, 1), order="C") @ np.ones((1, 2))
                objective -= cp.sum(cp.rel_entr(tau, cp.multiply(self.dynamics[i], spread)))
        self.problem = cp.Problem(cp.Maximize(objective), constraints)

    def bound(self, mdp: SyntheticMDP) -> np.ndarray:
        """F^ with the first action fixed to each flat action: (N_a,) (NaN where every floor failed, ``-inf`` where
        the evidence is infeasible)."""
        if (mdp.n_entities, mdp.horizon, mdp.n_actions) != self.shape:
            raise ValueError(f"VI CVX: built for shape {self.shape}, got "
                             f"{(mdp.n_entities, mdp.horizon, mdp.n_actions)}")
        from cvxpy.error import SolverError

        n_a = mdp.n_actions
        for i in range(mdp.n_entities):
            self.init[i].value = np.eye(2)[mdp.init_state[i]]
        out = np.full(n_a, np.nan)
        for a in range(n_a):
            self.first.value = np.eye(n_a)[a]
            for floor in PROBABILITY_FLOORS:
                for i in range(mdp.n_entities):
                    self.dynamics[i].value = np.maximum(mdp.tables[i].reshape(4 * n_a, 2), floor)
                try:
                    self.problem.solve(solver="CLARABEL")
                except SolverError:
                    continue
                if self.problem.status in ("optimal", "optimal_inaccurate"):
                    out[a] = float(self.problem.value)
                    break
                if self.problem.status == "infeasible":
                    out[a] = -np.inf
                    break
        return out
