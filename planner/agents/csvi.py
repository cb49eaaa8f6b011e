"""CSVI-Bwd (Wu and Khardon): collapsed variational inference of the action posterior given the reward evidence.

Same model as MFVI (``planner.agents.evidence``), but every variable except the actions is summed out: the
variational distribution is ``q(a) = prod_t q_t(a_t)`` over the flat actions and the bound is

    ELBO(q) = E_q[log P(O = 1 | a)] + sum_t E_{q_t}[log pi_t - log q_t]  <=  log P(O = 1),

tighter than MFVI's for the same ``q(a)`` because the states and the reward variables are marginalized instead of
approximated by independent marginals. For a deterministic action sequence, ``P(O = 1 | a)`` is the mean over slices
and terms of ``E[rho_r]``, computed by the product-approximation forward pass of ``planner.agents.marginals`` (in
its deterministic-action form, ``planner.agents.plan_forward``) on the softened dynamics (exact for one variable, or
variables that read only themselves); AISPFS estimates it from 50 sampled trajectories per action sequence instead.

Coordinate ascent over the decisions, ``q_t(a) ~ pi_t(a) exp(E_{q_-t}[log P(O = 1 | a_t = a, a_-t)])``, in the order
t = 0 .. K-1 per sweep. The expectation over the other decisions is exact (every joint value, weighted by q) when
they have at most ``samples`` joint values, otherwise a Monte Carlo average over ``samples`` sequences drawn from q
with the agent's generator (AISPFS: 20), shared by every candidate a_t; the sequences share their prefix's forward
pass. With the exact expectation every update maximizes the ELBO over q_t, so the ELBO never decreases; sampled
updates are noisy and need not. A sweep stops the inference once no probability moved by more than ``tol``, or after
``iterations`` sweeps (AISPFS csvi_max_iter: 10). The reported ELBO uses the same rule for E_q[log P(O | a)].

Intermediate variables (``FactoredMDP.intermediates``): the forward pass completes their marginals at every step
under each plan's action, level by level with the same product rule, before the step's rewards and transitions read
them (``IntermediatePlans``; ``ForwardModel.complete`` under one-hot actions), exact on a chain per slice. With
intermediates a leaf is refused by name.

With a leaf (option ``leaf``, ``planner.agents.leaf``; default none) ``P(O = 1 | a)`` adds the leaf's final reward
terms (``EvidenceModel.final``, on the steps' scale) at the last decision: the forward pass of
``evidence_for(steps_after)``, built once per number of steps after the window.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
from scipy.special import xlogy

from planner.agents.base import AgentError, Option
from planner.agents.evidence import EvidenceAgent, EvidenceModel, Inference
from planner.agents.marginals import ForwardModel
from planner.agents.plan_forward import PlanForwardModel, _PlanGroup
from planner.mdp import FactoredMDP, RewardTerm


class IntermediatePlans(PlanForwardModel):
    """``PlanForwardModel`` of an MDP with intermediates: flattened marginals ``flat`` ((n + m)*C, B) whose
    intermediate rows every step, expected reward and branch first complete under the elements' actions."""

    def __init__(self, model: ForwardModel, final: tuple[RewardTerm, ...] = ()) -> None:
        super().__init__(model, final)
        self.shape = (model.n_rows, model.n_values)
        self.levels = [[_PlanGroup.build(g, model.n_values) for g in level] for level in model.intermediate_levels]

    def complete(self, flat: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``flat`` ((n + m)*C, B|1) with the intermediates' rows computed under ``actions`` (B,): ((n + m)*C, B)."""
        out = np.array(np.broadcast_to(flat, (flat.shape[0], actions.shape[0])))
        rows = out.reshape(self.shape + (actions.shape[0],))
        for level in self.levels:
            for plan in level:
                rows[plan.group.outputs, :plan.group.card] = self._chosen(plan, out, actions)
        return out

    def step(self, flat: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return super().step(self.complete(flat, actions), actions)

    def expected_reward(self, flat: np.ndarray, actions: np.ndarray, last: bool = False) -> np.ndarray:
        return super().expected_reward(self.complete(flat, actions), actions, last)

    def branch(self, flat: np.ndarray, last: bool = False) -> tuple[np.ndarray, np.ndarray]:
        n_seq, n_a = flat.shape[1], self.model.mdp.n_actions
        actions = np.tile(np.arange(n_a), n_seq)                        # element s*N_a + a
        done = self.complete(np.repeat(flat, n_a, axis=1), actions)
        rewards = super().expected_reward(done, actions, last).reshape(n_seq, n_a)
        return rewards, super().step(done, actions)


class CSVIAgent(EvidenceAgent[PlanForwardModel]):
    """CSVI-Bwd: the most probable first action of the collapsed mean-field posterior over the actions."""

    name = "csvi"
    supports_intermediates = True   # leaf=none (see ``__init__``)
    options = EvidenceAgent.options + (
        Option("iterations", int, 10, "maximum coordinate-ascent sweeps per inference (AISPFS csvi_max_iter)",
               minimum=1),
        Option("samples", int, 20, "action sequences drawn from q per update (AISPFS act_seq_sample_size); the "
               "expectation is exact when the other decisions have at most this many joint values", minimum=1),
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        if mdp.intermediates and self.config["leaf"] != "none":
            raise AgentError(f"agent csvi: {mdp.name} has {mdp.n_intermediates} intermediate variables, which only "
                             f"leaf=none supports (got leaf={self.config['leaf']})")
        self.plans = self.model_for(0)
        self.model = self.plans.model

    def build_model(self, evidence: EvidenceModel) -> PlanForwardModel:
        """The forward pass of ``evidence``, its leaf terms final."""
        plans = IntermediatePlans if evidence.mdp.intermediates else PlanForwardModel
        return plans(ForwardModel(evidence.mdp), evidence.final)

    # ------------------------------------------------------------------ the collapsed likelihood
    def likelihood(self, state: np.ndarray, plans: np.ndarray, steps_after: int = 0) -> np.ndarray:
        """P(O = 1 | a) (B,) for deterministic plans (K, B) of flat action indices, in ``evidence_for(steps_after)``
        (its leaf terms at the last step)."""
        model = self.model_for(steps_after)
        steps = plans.shape[0]
        flat = model.point(state)
        value = np.zeros(plans.shape[1])
        for tau in range(steps):
            value += model.expected_reward(flat, plans[tau], last=tau + 1 == steps)
            if tau + 1 < steps:
                flat = model.step(flat, plans[tau])
        return value / steps

    def _branch_values(self, state: np.ndarray, others: np.ndarray, t: int, steps_after: int = 0) -> np.ndarray:
        """(S, N_a): the forward-pass value of every sequence ``others`` (K, S) with its action at slot ``t``
        replaced by each flat action; the S prefixes before ``t`` are propagated once, and slot ``t`` contracts
        each prefix's marginals once for all the actions."""
        model = self.model_for(steps_after)
        steps, n_seq = others.shape
        n_a = self.mdp.n_actions
        flat = model.point(state)
        value = np.zeros(n_seq)
        for tau in range(t):
            value = value + model.expected_reward(flat, others[tau])
            flat = model.step(flat, others[tau])
        rewards, flat = model.branch(flat, last=t + 1 == steps)       # (S|1, N_a), (n*C, (S|1)*N_a)
        value = (value[:, None] + rewards).reshape(-1)
        if t == 0:                                                    # one prefix, shared by the S sequences
            flat = np.tile(flat, (1, n_seq))
        for tau in range(t + 1, steps):
            actions = np.repeat(others[tau], n_a)
            value = value + model.expected_reward(flat, actions, last=tau + 1 == steps)
            if tau + 1 < steps:
                flat = model.step(flat, actions)
        return value.reshape(n_seq, n_a)

    def _sequences(self, q: np.ndarray, slots: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Values of the decisions ``slots`` (K, S; other rows 0) and their weights (S,): every joint value weighted
        by q when there are at most ``samples`` of them, else ``samples`` draws from q (weights 1/S)."""
        steps, n_a = q.shape
        samples = int(self.config["samples"])
        if not slots:
            return np.zeros((steps, 1), dtype=np.int64), np.ones(1)
        if n_a ** len(slots) <= samples:
            joint = np.array(list(itertools.product(range(n_a), repeat=len(slots))), dtype=np.int64).T
            seqs = np.zeros((steps, joint.shape[1]), dtype=np.int64)
            seqs[slots] = joint
            return seqs, np.prod([q[s, joint[j]] for j, s in enumerate(slots)], axis=0)
        cdf = np.cumsum(q, axis=1)
        draws = self.rng.random((steps, samples))
        seqs = np.minimum((draws[:, :, None] > cdf[:, None, :]).sum(axis=2), n_a - 1)
        seqs[[s for s in range(steps) if s not in slots]] = 0
        return seqs, np.full(samples, 1.0 / samples)

    def expected_log_likelihood(self, state: np.ndarray, q: np.ndarray, t: int, steps_after: int = 0) -> np.ndarray:
        """(N_a,): E over the other decisions (drawn from q) of log P(O = 1 | a_t = a, a_-t)."""
        others, weights = self._sequences(q, [s for s in range(q.shape[0]) if s != t])
        return weights @ np.log(self._branch_values(state, others, t, steps_after) / q.shape[0])

    def elbo(self, state: np.ndarray, q: np.ndarray, log_prior: np.ndarray, steps_after: int = 0) -> float:
        """The collapsed ELBO of ``q`` (K, N_a) under ``log_prior`` (K, N_a)."""
        seqs, weights = self._sequences(q, list(range(q.shape[0])))
        fit = float(weights @ np.log(self.likelihood(state, seqs, steps_after)))
        return fit + float((q * log_prior).sum()) - float(xlogy(q, q).sum())

    # ------------------------------------------------------------------ inference
    def infer(self, state: np.ndarray, steps: int, log_prior: np.ndarray, deadline: float | None,
              steps_after: int = 0) -> Inference:
        q = np.exp(log_prior)
        sweeps, converged = 0, False
        while sweeps < int(self.config["iterations"]) and not converged:
            change = 0.0
            for t in range(steps):
                logits = log_prior[t] + self.expected_log_likelihood(state, q, t, steps_after)
                new = np.exp(logits - logits.max())
                new /= new.sum()
                change = max(change, float(np.abs(new - q[t]).max()))
                q[t] = new
                if deadline is not None and time.monotonic() >= deadline:
                    return Inference(q, self.elbo(state, q, log_prior, steps_after), sweeps + 1, False)
            sweeps += 1
            converged = change <= float(self.config["tol"])
        return Inference(q, self.elbo(state, q, log_prior, steps_after), sweeps, converged)
