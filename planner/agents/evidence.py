"""Planning as inference with the reward as evidence (Wu and Khardon, PGM 2022): the model shared by MFVI and CSVI.

A lookahead of ``K`` decisions is a dynamic Bayesian network over slices ``t = 0 .. K-1``: state variables ``x_t``
(``x_0`` observed), flat actions ``a_t`` with a prior ``pi_t`` (uniform, or the previous EM round's posterior), and
the transitions ``P(x_{t+1} | x_t, a_t)`` for ``t <= K-2`` (the state after the last decision is never rewarded).
Rewards enter as binary evidence:

* every reward term ``r`` (action costs included) gets one binary variable per slice, ``y_{t,r}`` with
  ``P(y_{t,r} = 1 | pa_r(x_t), a_t) = rho_r``, the term's value mapped affinely into (0, 1) by one map for all
  terms, ``rho = (R - lo) / (hi - lo)``, ``lo = min - eps``, ``hi = max`` over every entry of every term
  (``eps = 1e-3`` of the range; clipped to ``[soften, 1 - soften]``);
* a same-slice chain ``s_{t,1..N_r}`` averages the ``y``: ``s_{t,1}`` copies ``y_{t,1}`` and
  ``P(s_{t,k} = 1 | s_{t,k-1}, y_{t,k}) = ((k-1) s_{t,k-1} + y_{t,k}) / k``; ``r_t = s_{t,N_r}``;
* a cross-slice chain averages the ``r_t`` the same way, ``c_1 = r_0``, ``P(c_k = 1 | c_{k-1}, r_{k-1}) =
  ((k-1) c_{k-1} + r_{k-1}) / k``, and the evidence is ``c_K = 1``.

So ``P(O = 1 | x, a) = mean over slices and terms of rho``, an affine function of the return: the posterior over
actions given ``O = 1`` weighs every action sequence by its expected (normalized) return. The chain gates are
softened like the transitions (``soften`` at the deterministic corners) so that the mean-field expectations of
their logarithms are finite; the collapsed likelihood of CSVI uses the exact average.

Transitions are mixed with the uniform distribution, ``(1 - card * soften) P + soften``, so that no probability is
0 (mean field takes logarithms; AISPFS's SPUDD parser clips to ``[1e-4, 1 - 1e-4]`` for the same reason). Both
agents plan on these softened dynamics, so their ELBOs bound the same ``log P(O = 1 | x_0)``.

Differences from AISPFS (github.com/Zhennan-Wu/AISPFS), read for the model only: one normalization for every term
computed from the terms' own range (AISPFS adds 0 to the range, which makes the action depend on a constant shift of
the rewards, and gives its CSVI a different, total-reward normalization; we use MFVI's per-term model in both so
that their bounds are comparable); an entropy of the categorical action that is the categorical one; EM rounds off
by default (``em_steps = 0``): AISPFS's ``em_steps = 3`` in ``alg_param.json`` belongs to its *Fwd* variants, and
MFVI-Bwd / CSVI-Bwd are the plain posterior.
"""

from __future__ import annotations

import dataclasses
import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Generic, TypeVar

import numpy as np

from planner.agents.base import LOOKAHEAD_OPTION, SEED_OPTION, Agent, Diagnostics, Option
from planner.agents.leaf import LEAF_OPTION, leaf_for
from planner.mdp import FactoredMDP, RewardTerm, Transition

EM_FLOOR = 1e-9
M = TypeVar("M")

SOFTEN_OPTION = Option("soften", float, 1e-4, "weight of the uniform distribution mixed into every transition and "
                       "reward gate, so that their logarithms are finite (AISPFS clips to [1e-4, 1 - 1e-4])",
                       minimum=1e-12, maximum=0.01)
EM_OPTION = Option("em_steps", int, 0, "EM rounds after the first inference: the action posterior becomes the prior "
                   "and inference reruns (0 = the Bwd posterior; AISPFS's Fwd variants use 3)", minimum=0)
TOL_OPTION = Option("tol", float, 0.1, "stop once no probability moved by more than this in a sweep (AISPFS "
                    "vi_conv_threshold)", minimum=0.0)


def soften_table(table: np.ndarray, soften: float) -> np.ndarray:
    """``table`` (..., card) of distributions mixed with the uniform one: ``(1 - card * soften) P + soften``."""
    card = table.shape[-1]
    return (1.0 - card * soften) * table + soften


def gate_log_tables(count: int, soften: float) -> np.ndarray:
    """(count, 2, 2, 2) log P(out | prev, in) of the averaging gates k = 1 .. count: P(out = 1) = ((k-1) prev + in)
    / k, clipped to [soften, 1 - soften] (gate 1 copies ``in``)."""
    k = np.arange(1, count + 1, dtype=np.float64)[:, None, None]
    prev = np.array([0.0, 1.0])[None, :, None]
    inp = np.array([0.0, 1.0])[None, None, :]
    p_one = np.clip(((k - 1) * prev + inp) / k, soften, 1.0 - soften)
    return np.log(np.stack([1.0 - p_one, p_one], axis=-1))


@dataclass(frozen=True)
class EvidenceModel:
    """The reward-as-evidence model of one MDP, with the terms of a leaf value at the window's last slice (if any).

    ``mdp``: the softened transitions and, as reward terms, ``rho_r / N`` with ``N = n_terms`` (so an expected
    return of that MDP over K slices is ``K * P(O = 1)``); ``rho``: the terms' rho tables (shape of each term's
    table); ``lo``, ``hi``: the affine map ``rho = (R - lo) / (hi - lo)``; ``final``: the leaf's final reward terms
    (``planner.agents.leaf``) as ``rho_l / N`` terms, read at the last slice only (their reward variables are 0 on
    the other slices), each mapped by ``rho_l = (L_l - lo_l) / (hi - lo)`` with its own offset ``lo_l`` (their sum
    ``final_lo``) and the steps' scale, so that ``P(O = 1)`` stays affine in the return plus the leaf value; the
    scale widens to hold every leaf term's range; ``final_rho``: their rho tables. N = N_r + N_L.
    """

    mdp: FactoredMDP
    rho: tuple[np.ndarray, ...]
    lo: float
    hi: float
    soften: float
    final: tuple[RewardTerm, ...] = ()
    final_rho: tuple[np.ndarray, ...] = ()
    final_lo: float = 0.0

    @classmethod
    def build(cls, mdp: FactoredMDP, soften: float, final: tuple[RewardTerm, ...] = ()) -> EvidenceModel:
        terms = mdp.rewards or (RewardTerm((), np.zeros(mdp.n_actions, dtype=np.int32), np.zeros(1), "none"),)
        low = min(float(t.table.min()) for t in terms)
        high = max(float(t.table.max()) for t in terms)
        span = high - low if high > low else 1.0
        lo, hi = low - 1e-3 * span, high if high > low else low + 1.0
        widest = max((float(t.table.max() - t.table.min()) for t in final), default=0.0)
        scale = max(hi - lo, widest * (1.0 + 1e-3))
        if final:
            hi = lo + scale
        n_all = len(terms) + len(final)
        rho = tuple(np.clip((t.table - lo) / scale, soften, 1.0 - soften) for t in terms)
        offsets = [float(t.table.min()) - 1e-3 * scale for t in final]
        final_rho = tuple(np.clip((t.table - o) / scale, soften, 1.0 - soften)
                          for t, o in zip(final, offsets, strict=True))
        transitions = tuple(Transition(tr.parents, tr.action_class, soften_table(tr.table, soften))
                            for tr in mdp.transitions)
        rewards = tuple(RewardTerm(t.parents, t.action_class, r / n_all, t.label)
                        for t, r in zip(terms, rho, strict=True))
        finals = tuple(RewardTerm(t.parents, t.action_class, r / n_all, t.label)
                       for t, r in zip(final, final_rho, strict=True))
        soft = dataclasses.replace(mdp, transitions=transitions, rewards=rewards, invariants=())
        return cls(soft, rho, lo, hi, soften, finals, final_rho, float(sum(offsets)))

    @property
    def n_terms(self) -> int:
        """N: the reward variables per slice, the MDP's terms and the leaf's."""
        return len(self.rho) + len(self.final_rho)

    def expected_return(self, p_evidence: float, steps: int) -> float:
        """The expected return (plus the leaf value) over ``steps`` decisions that corresponds to ``P(O = 1) =
        p_evidence`` (ignoring the clipping of rho)."""
        return (steps * self.n_terms * (self.hi - self.lo) * p_evidence + steps * len(self.rho) * self.lo
                + self.final_lo)


# The first decision's log prior of an action illegal in the decision's state: a probability of 1e-304, not 0, so
# that q log prior stays finite (0) where its marginal q vanishes; the choice itself is masked (``Agent.break_tie``).
ILLEGAL_LOG_PRIOR = -700.0


def em_prior(q: np.ndarray) -> np.ndarray:
    """The next EM round's log prior (K, N_a) from the posterior ``q`` (K, N_a): floored at 1e-9, renormalized."""
    floored = np.maximum(q, EM_FLOOR)
    return np.log(floored / floored.sum(axis=1, keepdims=True))


@dataclass
class Inference:
    """What one inference returns: the action marginals ``q`` (K, N_a), the ELBO, the sweeps run, and whether the
    sweeps converged before the iteration limit and the deadline."""

    q: np.ndarray
    elbo: float
    sweeps: int
    converged: bool


class EvidenceAgent(Agent, Generic[M]):
    """Base of MFVI and CSVI: EM rounds around ``infer``, then the most probable first action. With a leaf (option
    ``leaf``, ``planner.agents.leaf``; default none) the evidence model of a window followed by ``r`` steps holds the
    leaf's final reward terms at its last slice (``evidence_for(r)``), and the agent's inference model ``M`` of it
    (``model_for(r)``) is built once per r."""

    options: ClassVar[tuple[Option, ...]] = (SEED_OPTION, LOOKAHEAD_OPTION, SOFTEN_OPTION, EM_OPTION, TOL_OPTION,
                                             LEAF_OPTION)

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        self.evidence = EvidenceModel.build(mdp, float(self.config["soften"]))
        self.leaf = leaf_for(self.config["leaf"], mdp)
        self._leaf_evidence: dict[int, EvidenceModel] = {}
        self._models: dict[int, M] = {}

    def evidence_for(self, steps_after: int) -> EvidenceModel:
        """The evidence model of a window followed by ``steps_after`` steps: the plain one without a leaf or at the
        horizon, else the one with the leaf's final reward terms (cached per ``steps_after``)."""
        if self.leaf is None or not steps_after:
            return self.evidence
        if steps_after not in self._leaf_evidence:
            self._leaf_evidence[steps_after] = EvidenceModel.build(self.mdp, float(self.config["soften"]),
                                                                   self.leaf.final_rewards(steps_after))
        return self._leaf_evidence[steps_after]

    @abstractmethod
    def build_model(self, evidence: EvidenceModel) -> M:
        """The agent's inference model of one evidence model."""

    def model_for(self, steps_after: int) -> M:
        """The inference model of ``evidence_for(steps_after)`` (one per ``steps_after`` with a leaf, else one)."""
        key = steps_after if self.leaf is not None else 0
        if key not in self._models:
            self._models[key] = self.build_model(self.evidence_for(key))
        return self._models[key]

    @abstractmethod
    def infer(self, state: np.ndarray, steps: int, log_prior: np.ndarray, deadline: float | None,
              steps_after: int = 0) -> Inference:
        """Posterior action marginals for ``state`` (n,) over ``steps`` decisions under ``log_prior`` (K, N_a), in
        the evidence model ``evidence_for(steps_after)``."""

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        steps = self.lookahead_for(steps_left)
        after = steps_left - steps if self.leaf is not None else 0
        log_prior = np.full((steps, self.mdp.n_actions), -np.log(self.mdp.n_actions))
        if self.legal_now is not None:  # the first decision's prior is uniform over the legal actions
            log_prior[0] = np.where(self.legal_now, -np.log(self.legal_now.sum()), ILLEGAL_LOG_PRIOR)
        result = self.infer(state, steps, log_prior, deadline, after)
        sweeps, rounds = result.sweeps, 0
        while rounds < int(self.config["em_steps"]) and not (deadline is not None and time.monotonic() >= deadline):
            result = self.infer(state, steps, em_prior(result.q), deadline, after)
            sweeps, rounds = sweeps + result.sweeps, rounds + 1
        with np.errstate(divide="ignore"):
            action = self.break_tie(np.log(result.q[0]))
        estimate = self.evidence_for(after).expected_return(float(np.exp(result.elbo)), steps)
        return Diagnostics(action=action, value=result.elbo, iterations=sweeps, converged=result.converged,
                           extra={"lookahead": steps, "em_rounds": rounds, "q_first": float(result.q[0, action]),
                                  "return_estimate": estimate})
