"""One synthetic MDP of the Figure 2 study: every method's estimate of the best utility and its next action.

The quantity of interest is the pure-planning utility ``F = log max_pi P(goal)`` (``planner.paper.inference``; with
a single 0/1 reward every utility is a monotone function of P(goal), so every method's estimate is mapped to this
scale). Per method:

* exact types (enumeration): MAP, MMAP, marginal, marginal^U and planning itself;
* planners on ``SyntheticMDP.to_factored()`` over T decisions: ``arollout`` (log of its best first-action value),
  ``sogbofa`` (log of the value of its polished plan), ``vbp`` (its value ``(1/w) log E~[exp(w R)]`` inverted to
  ``P = (exp(w v) - 1) / (exp(w) - 1)``, ``w = lam``), ``vilp`` (log of the best first action's LP bound), ``mfvi`` and
  ``csvi`` (log of the expected return their ELBO corresponds to under the uniform prior policy, an estimate of
  P(goal | random actions), like marginal^U);
* ``lc_star``: SOGBOFA-LC*, the best open-loop plan under the product approximation, by enumeration;
* ``vi_cvx``: the concave bound at lambda = 1 (``planner.paper.vi_cvx``), when cvxpy is installed.

Probabilities are floored at ``FLOOR`` before the logarithm. The next action of a method is its argmax, or the
agent's own choice (seeded by the MDP's index); its advantage is ``Q*(x_1, a) - V*(x_1)`` in probability units
(<= 0), averaged over the actions that tie in the method's scores.
"""

from __future__ import annotations

import numpy as np

from planner.agents import build_agent
from planner.agents.arollout import ARolloutAgent
from planner.agents.vilp import VILPAgent
from planner.paper.inference import TYPES, conformant_scores, pure_planning_types
from planner.paper.synthetic import SyntheticMDP, generate
from planner.paper.vi_cvx import ConcaveBound

AGENTS = ("arollout", "sogbofa", "vbp", "vilp", "mfvi", "csvi")
METHODS = TYPES + AGENTS + ("lc_star", "vi_cvx")
FLOOR = 1e-12
_TIE = 1e-9


def _log(p: float) -> float:
    return float(np.log(max(p, FLOOR)))


def _tied_advantage(scores: np.ndarray, advantage: np.ndarray) -> float:
    """The mean advantage over the actions whose score ties the best one (all of them if no score is finite)."""
    top = scores.max()
    if not np.isfinite(top):
        return float(advantage.mean())
    tied = scores >= top - _TIE * max(1.0, abs(float(top)))
    return float(advantage[tied].mean())


def draw(index: int, seed: int, entities: int, horizon: int) -> SyntheticMDP:
    """MDP number ``index`` of the study seeded by ``seed``: its entropy target uniform in [0, 1]."""
    rng = np.random.default_rng([seed, index])
    return generate(rng, float(rng.uniform()), entities=entities, horizon=horizon)


def evaluate(mdp: SyntheticMDP, index: int, vbp_lam: float, cvx: ConcaveBound | None) -> dict[str, float]:
    """The row of one MDP: its entropy, the exact utility, and per method ``<m>_estimate`` (log units),
    ``<m>_error`` (estimate - F^planning) and ``<m>_advantage``."""
    P, goal, start = mdp.joint()
    steps = mdp.horizon
    types = pure_planning_types(P, goal, start, steps)
    q_star = np.exp(types["planning"].first)
    advantage = q_star - q_star.max()
    estimates: dict[str, float] = {name: t.value for name, t in types.items()}
    advantages = {name: _tied_advantage(t.first, advantage) for name, t in types.items()}

    factored = mdp.to_factored(f"synthetic_{index}")
    state = factored.init_state
    for name in AGENTS:
        options: dict[str, object] = {"lookahead": steps, "seed": index}
        if name == "vbp":
            options["lam"] = vbp_lam
        agent = build_agent(name, factored, **options)
        agent.reset(index)
        if isinstance(agent, VILPAgent):
            values, _ = agent.lp_values(state, steps, None, skip_ties=False, prune=False)
            if not np.isfinite(values).any():          # every LP failed: no estimate, the agent's fallback action
                action, estimates[name] = agent.act(state, steps), np.nan
            else:
                action = agent.break_tie(np.where(np.isfinite(values), values, -np.inf))
                estimates[name] = _log(float(np.nanmax(values)))
        elif isinstance(agent, ARolloutAgent):
            scores = agent.scores(state, steps)
            action = agent.break_tie(scores)
            estimates[name] = _log(float(scores.max()))
        else:
            action = agent.act(state, steps)
            if agent.last.value is None:
                raise RuntimeError(f"{name} reported no value estimate")   # every planner of the study reports one
            value = float(agent.last.value)
            if name == "vbp":
                estimates[name] = _log((np.exp(vbp_lam * value) - 1.0) / (np.exp(vbp_lam) - 1.0))
            elif name in ("mfvi", "csvi"):
                estimates[name] = _log(float(agent.last.extra["return_estimate"]))
            else:
                estimates[name] = _log(value)
        advantages[name] = float(advantage[action])

    lc = conformant_scores(factored, state, steps)
    estimates["lc_star"] = _log(float(lc.max()))
    advantages["lc_star"] = _tied_advantage(lc, advantage)
    if cvx is not None:
        bound = cvx.bound(mdp)
        estimates["vi_cvx"] = float(bound.max())
        advantages["vi_cvx"] = _tied_advantage(bound, advantage)

    truth = types["planning"].value
    row: dict[str, float] = {"index": index, "entropy": mdp.entropy, "exponent": mdp.exponent, "utility": truth}
    for name in METHODS:
        if name in estimates:
            row[f"{name}_estimate"] = estimates[name]
            row[f"{name}_error"] = estimates[name] - truth
            row[f"{name}_advantage"] = advantages[name]
    return row


def binned(entropy: np.ndarray, values: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                      np.ndarray]:
    """``values`` (M,) grouped into ``bins`` equal-width bins of ``entropy`` (M,) over [0, 1]: the bin centres,
    means, standard errors of the mean (0 for a single value) and counts, each (bins,); NaN values are ignored
    and an empty bin has NaN mean and error."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(entropy, edges[1:-1]), 0, bins - 1)
    means, errors, counts = np.full(bins, np.nan), np.full(bins, np.nan), np.zeros(bins, dtype=np.int64)
    for b in range(bins):
        picked = values[(which == b) & np.isfinite(values)]
        counts[b] = picked.size
        if picked.size:
            means[b] = picked.mean()
            errors[b] = picked.std(ddof=1) / np.sqrt(picked.size) if picked.size > 1 else 0.0
    return 0.5 * (edges[:-1] + edges[1:]), means, errors, counts
