"""MFVI-Bwd (Wu and Khardon): mean-field variational inference of the action posterior given the reward evidence.

The model is ``planner.agents.evidence``: states, actions, per-term reward variables ``y``, the same-slice chain ``s``
and the cross-slice chain ``c`` with the evidence ``c_K = 1``. The variational distribution is fully factorized, one
marginal per variable: ``mu`` (K, n, C) for the states (slice 0 is the observed state), ``q`` (K, N_a) for the
actions, and the probabilities of 1 of ``y`` (K, N_r), ``s`` (K, N_r) and ``c`` (K + 1; ``c_0`` and ``c_K`` fixed
at 1). The ELBO is

    sum over factors f of E_q[log f] + sum_t E_q[log pi_t(a_t)] + sum over free variables of H(q_v)  <=  log P(O = 1).

Coordinate ascent: the update of one variable, ``q_v(value) ~ exp(sum over f containing v of E_{q(-v)}[log f |
value])``, maximizes the ELBO over that marginal with the others fixed. Variables that share no factor can be updated
together without losing that property, so a sweep runs blocks of such variables, each block one vectorized update:
the reward variables, the chains by parity of their position, all actions, then the states by parity of their slice
and by colour (a greedy colouring of the variables that are parents of a common factor). The ELBO never decreases
over a sweep. The expectations ``E[log f | value]`` are the partial derivatives of the factors' expected logs with
respect to the marginals; they come from the grouped contractions of ``planner.agents.marginals`` (each factor's
log table contracted with the joint of its parents, then differentiated by the reverse pass). In the factors a block
reads as a parent, the block's variable (one per factor, by the colouring) is made the factor's last parent, so only
its derivative is taken, from the table's product with the other parents' joint.

Mean field on the averaging chains is a crude approximation: the bound is far below CSVI's, it has local optima (on
one-variable MDPs too), and with several reward terms a fixed point can switch one term's variable off (``y = 0``,
its chain prefix 0) and explain the evidence by the others, so the action need not follow the summed reward even
with one decision left. With one reward term and one decision the fixed point is the exact posterior.

Deterministic moves make the bound zero-forcing: ``E_q[log P(x' | x, a)]`` costs ``log soften`` on every mass of
``q(x')`` the action cannot produce, so the first action update, against the forward pass of the uniform prior,
prefers the actions that most actions agree with, and every later update keeps that choice. On crossing_traffic 1
(robot at (x3,y1), goal (x3,y3)) three of the five actions leave the robot where it is: from this start the fixed
point stays (ELBO -11.17 at lookahead 4) while the same sweeps started from the plan "north, north, ..." reach a
fixed point that moves north with ELBO -4.63, so MFVI plays noop (-40) where CSVI moves (-14.7). AISPFS's start
(every state marginal 1/2, with our sweep order) stalls at the same stay (ELBO -10.84).
``test_majority_of_staying_actions_locks_mean_field_at_the_start`` pins it on one variable. Option ``starts=plans``
(default ``prior``, AISPFS's single neutral start) also starts from every constant plan and keeps the fixed point
with the highest ELBO, the same objective searched from N_a + 1 starts.

With a leaf (option ``leaf``, ``planner.agents.leaf``; default none) the evidence model holds the leaf's final
reward terms on the last slice (``EvidenceModel.final``): their reward variables are free on slice K-1 and the
constant 0 before it (no factor, no entropy; the same-slice gates read them), their groups are contracted on slice
K-1 only, and the colouring also separates their parents. One model per number of steps after the window.

Intermediate variables (``FactoredMDP.intermediates``, variables ``n + j`` of a slice; leaf=none only): on slices
1..K-1 they are mean-field variables like the states (``mu`` is (K, n + m, C)), their tables, softened like the
transitions', factors of their own slice, and the colouring also separates an intermediate from its parents. On
slice 0 they are not free: the observed state extended by the intermediates under each flat action
(``ForwardModel.complete`` under the one-hot action; exact for deterministic ones and for stochastic ones that read
only state variables) makes every slice-0 transition and reward term a table over the flat action, its expectation
exact under q(a_0); their own factors and entropies are left out (for the exact conditional they cancel). Free
slice-0 intermediates would be forced by the zero-forcing bound to one value against a spread q(a_0), as
deterministic moves are (above), and would lose the exact one-decision posterior; computed, the first slice is that
of the MDP with the intermediates folded into its tables (``tests/agents/test_mfvi_intermediates.py``).

A sweep stops the inference once no probability moved by more than ``tol`` (AISPFS's criterion, 0.1) or after
``iterations`` sweeps (AISPFS: 100). State marginals start from the forward pass of the prior policy (AISPFS starts
every state at 1/2), actions at the prior, reward and chain variables at 1/2.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.special import expit, xlogy

from planner.agents.base import AgentError, Option
from planner.agents.evidence import EvidenceAgent, EvidenceModel, Inference, gate_log_tables, soften_table
from planner.agents.marginals import (
    ForwardModel,
    _build_groups,
    _contract,
    _Contraction,
    _contraction_grads,
    _flat_marginals,
    _Group,
)
from planner.mdp import FactoredMDP, RewardTerm

_PLAN_FLOOR = 1e-6          # the other actions' weight in a constant plan's start (its logarithm stays finite)
_Term = tuple[_Group, np.ndarray, np.ndarray, np.ndarray, int]   # group, w, mixed, child, first slice (_factors)


@dataclass
class Belief:
    """The mean-field marginals of one inference (shapes in the module docstring) and the contractions of the
    factors' log tables with the current state marginals (``None`` once the states moved)."""

    mu: np.ndarray
    q: np.ndarray
    log_prior: np.ndarray
    y: np.ndarray
    s: np.ndarray
    c: np.ndarray
    contractions: tuple[list[_Contraction], list[_Contraction]] | None = field(default=None, repr=False)
    origin: tuple[list[np.ndarray], list[np.ndarray]] = field(default=([], []), repr=False)

    @property
    def steps(self) -> int:
        return int(self.q.shape[0])


@dataclass(frozen=True)
class Block:
    """Variables updated together: ``kind`` is states / actions / rewards / same_chain / time_chain; for states,
    ``slices`` (T,), the ``colour`` and its ``variables`` (V,); for the chains, ``parity`` of the position."""

    kind: str
    slices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    variables: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    parity: int = 0
    colour: int = 0


def _binary(p: np.ndarray) -> np.ndarray:
    """(..., 2) distributions from probabilities of 1 (...)."""
    return np.stack([1.0 - p, p], axis=-1)


def _binary_entropy(p: np.ndarray) -> float:
    return float(-(xlogy(p, p) + xlogy(1.0 - p, 1.0 - p)).sum())


def _subgroups(mdp: FactoredMDP, factors: list[tuple[tuple[int, ...], np.ndarray, np.ndarray]], cards: list[int],
               keep: list[int], last: set[int] | None = None, shift: int = 0) -> list[_Group]:
    """The groups of the factors ``keep`` (indices into ``factors``), their ``outputs`` mapped back to those indices
    plus ``shift``; with ``last``, each factor's parent in ``last`` (one per factor) becomes its last parent (the
    table's axes follow), so that it is the last of the right parents of its group's split. Parents may be
    intermediates (``FactoredMDP.extended_cardinality``)."""
    index = np.array(keep, dtype=np.int64) + shift
    chosen = [factors[f] for f in keep]
    if last is not None:
        chosen = [_parent_last(parents, action_class, table, last) for parents, action_class, table in chosen]
    groups = _build_groups(mdp, chosen, [cards[f] for f in keep], mdp.extended_cardinality) if keep else []
    return [dataclasses.replace(g, outputs=index[g.outputs]) for g in groups]


def _parent_last(parents: tuple[int, ...], action_class: np.ndarray, table: np.ndarray,
                 last: set[int]) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """The factor with its parent in ``last`` moved to the end of ``parents`` and of the table's parent axes."""
    (pos,) = [k for k, p in enumerate(parents) if p in last]
    order = parents[:pos] + parents[pos + 1:] + (parents[pos],)
    return order, action_class, np.moveaxis(table, pos, len(parents) - 1)


def _last_parent_grads(group: _Group, flat: np.ndarray, d_mixed: np.ndarray, n_values: int,
                       d_flat: np.ndarray) -> None:
    """Accumulate into ``d_flat`` (n*C*B,) the gradient of sum(d_mixed * mixed), ``mixed`` the group's table
    contracted with the parent marginals ``flat`` (n*C, B), with respect to the marginals of each factor's last
    parent only, when that parent is the last of the group's right parents: the table's product with the left joint
    holds every left parent, so neither the right joint, nor a second pass over the table, nor any other parent's
    gradient is needed. ``d_mixed`` is (G, W, B)."""
    g, b = group.size, flat.shape[1]
    card = group.parent_cards[-1]
    left = flat[group.gather[0]].prod(axis=0)                                             # (G, L, B)
    partial = (np.swapaxes(group.table, 1, 2) @ left).reshape(g, group.right_size, -1, b)  # (G, R, W, B)
    d_right = (partial * d_mixed[:, None, :, :]).sum(axis=2).reshape(g, -1, card, b)      # (G, R/c, c, B)
    others = flat[group.gather[1][:-1, :, ::card]].prod(axis=0)                           # (G, R/c, B)
    grad = np.einsum("gqvb,gqb->gvb", d_right, others)                                    # (G, c, B)
    rows = group.gather[1][-1, :, 0] // n_values                                           # (G,) the last parents
    cells = ((rows[:, None] * n_values + np.arange(card))[:, :, None] * b + np.arange(b)).ravel()
    d_flat += np.bincount(cells, grad.ravel(), minlength=d_flat.size)


def colour_conflicts(mdp: FactoredMDP, final: tuple[RewardTerm, ...] = ()) -> np.ndarray:
    """(n + m,) a greedy colouring (highest degree first) of the graph joining every two parents of a common
    transition, reward term or ``final`` term, and every two of an intermediate and its parents (its factor lies in
    its own slice): variables of one colour and one slice share no factor."""
    n = mdp.n_states + mdp.n_intermediates
    neighbours: list[set[int]] = [set() for _ in range(n)]
    same_slice = [tr.parents + (mdp.n_states + j,) for j, tr in enumerate(mdp.intermediates)]
    factors = [tr.parents for tr in mdp.transitions] + [term.parents for term in mdp.rewards + final] + same_slice
    for parents in factors:
        for i in parents:
            neighbours[i].update(p for p in parents if p != i)
    colour = np.full(n, -1, dtype=np.int64)
    for i in sorted(range(n), key=lambda v: (-len(neighbours[v]), v)):
        taken = {int(colour[j]) for j in neighbours[i] if colour[j] >= 0}
        colour[i] = next(c for c in range(n) if c not in taken)
    return colour


class MeanFieldModel:
    """The grouped log tables, colouring and gates of one MDP's evidence model (built once, shared by decisions)."""

    def __init__(self, evidence: EvidenceModel) -> None:
        mdp = evidence.mdp
        self.evidence = evidence
        self.n_states, self.m = mdp.n_states, mdp.n_intermediates
        extended = mdp.extended_cardinality
        self.n, self.n_values = self.n_states + self.m, int(extended.max())
        self.valid = np.arange(self.n_values)[None, :] < extended[:, None]
        self.forward = ForwardModel(mdp)
        transitions = [(tr.parents, tr.action_class, np.log(tr.table)) for tr in mdp.transitions]
        cards = [int(c) for c in mdp.cardinality]
        inters = [(tr.parents, tr.action_class, np.log(soften_table(tr.table, evidence.soften)))
                  for tr in mdp.intermediates]
        inter_cards = [int(c) for c in extended[self.n_states:]]
        rewards = [(term.parents, term.action_class, np.log(_binary(rho)))
                   for term, rho in zip(mdp.rewards, evidence.rho, strict=True)]
        finals = [(term.parents, term.action_class, np.log(_binary(rho)))
                  for term, rho in zip(evidence.final, evidence.final_rho, strict=True)]
        self.n_step_terms = len(rewards)
        self.transition_groups = _build_groups(mdp, transitions, cards, extended)
        self.reward_groups = _build_groups(mdp, rewards, [2] * len(rewards), extended)
        self.inter_groups = _subgroups(mdp, inters, inter_cards, list(range(self.m)), shift=self.n_states)
        self.final_groups = self._shifted(_build_groups(mdp, finals, [2] * len(finals)) if finals else [])
        self.colour = colour_conflicts(mdp, evidence.final)
        # slice 0 with intermediates: the factors' tables per flat action (their classes the actions)
        n_a = mdp.n_actions
        self.origin_groups = [[dataclasses.replace(g, classes=np.tile(np.eye(n_a), (1, g.size)), n_classes=n_a)
                               for g in groups] for groups in (self.transition_groups, self.reward_groups)]
        # per colour: the transitions of its variables, the transitions, reward terms and final terms that read one
        # of them; the intermediates of its variables and the intermediates that read one of them
        self.colour_groups: list[tuple[list[_Group], list[_Group], list[_Group], list[_Group]]] = []
        self.colour_inters: list[tuple[list[_Group], list[_Group]]] = []
        for c in range(int(self.colour.max(initial=-1)) + 1):
            mine = set(np.flatnonzero(self.colour == c).tolist())
            self.colour_groups.append((
                _subgroups(mdp, transitions, cards, [i for i in range(self.n_states) if i in mine]),
                _subgroups(mdp, transitions, cards, [i for i, f in enumerate(transitions) if mine & set(f[0])],
                           mine),
                _subgroups(mdp, rewards, [2] * len(rewards),
                           [r for r, f in enumerate(rewards) if mine & set(f[0])], mine),
                self._shifted(_subgroups(mdp, finals, [2] * len(finals),
                                         [r for r, f in enumerate(finals) if mine & set(f[0])], mine))))
            self.colour_inters.append((
                _subgroups(mdp, inters, inter_cards, [j for j in range(self.m) if self.n_states + j in mine],
                           shift=self.n_states),
                _subgroups(mdp, inters, inter_cards, [j for j, f in enumerate(inters) if mine & set(f[0])], mine,
                           shift=self.n_states)))
        self.same_gates = gate_log_tables(evidence.n_terms, evidence.soften)       # (N_r, 2, 2, 2)
        self._time_gates: dict[int, np.ndarray] = {}
        self._blocks: dict[int, list[Block]] = {}

    def _shifted(self, groups: list[_Group]) -> list[_Group]:
        """Final-term groups with their outputs moved to the final terms' reward variables (after the steps')."""
        return [dataclasses.replace(g, outputs=g.outputs + self.n_step_terms) for g in groups]

    # ------------------------------------------------------------------ set-up
    def time_gates(self, steps: int) -> np.ndarray:
        """(K, 2, 2, 2) log tables of the cross-slice gates."""
        if steps not in self._time_gates:
            self._time_gates[steps] = gate_log_tables(steps, self.evidence.soften)
        return self._time_gates[steps]

    def blocks(self, steps: int) -> list[Block]:
        """The blocks of one sweep over ``steps`` slices, in update order."""
        if steps not in self._blocks:
            blocks = [Block("rewards"), Block("same_chain", parity=0), Block("same_chain", parity=1),
                      Block("time_chain", parity=1), Block("time_chain", parity=0), Block("actions")]
            for parity in (1, 0):
                slices = np.array([t for t in range(1, steps) if t % 2 == parity], dtype=np.int64)
                if slices.size:
                    blocks += [Block("states", slices, np.flatnonzero(self.colour == c), colour=c)
                               for c in range(len(self.colour_groups))]
            self._blocks[steps] = blocks
        return self._blocks[steps]

    def initial(self, state: np.ndarray, log_prior: np.ndarray, start: np.ndarray | None = None) -> Belief:
        """Marginals before the first sweep: the forward pass of the action distributions ``start`` (K, N_a; default
        the prior) for the states, ``start`` for the actions, 1/2 for the reward and chain variables (``c_0 = c_K =
        1``; the final terms' reward variables 0 before the last slice)."""
        steps = log_prior.shape[0]
        prior = np.exp(log_prior) if start is None else start
        mu = np.zeros((steps, self.n, self.n_values))
        m = self.forward.point_marginals(state)
        mu[0] = m[0]
        for t in range(1, steps):
            m = self.forward.complete(self.forward.step(m, prior[t - 1:t]), prior[t:t + 1])
            mu[t] = m[0]
        c = np.full(steps + 1, 0.5)
        c[0] = c[-1] = 1.0
        n_terms = self.evidence.n_terms
        y = np.full((steps, n_terms), 0.5)
        y[:-1, self.n_step_terms:] = 0.0
        belief = Belief(mu, prior.copy(), log_prior, y, np.full((steps, n_terms), 0.5), c)
        if self.m:
            belief.origin = self._origin(state)
        return belief

    def _origin(self, state: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Slice 0 of an MDP with intermediates: every transition and reward group's expected log table per flat
        action, (G, N_a, card, 1), its parents the observed ``state`` (n,) extended by the intermediates under that
        action (``ForwardModel.complete`` under the one-hot action: exact for deterministic intermediates)."""
        n_a = self.evidence.mdp.n_actions
        flat = _flat_marginals(self.forward.complete(self.forward.point_marginals(state), np.eye(n_a)))
        out: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
        for groups, tables in zip((self.transition_groups, self.reward_groups), out, strict=True):
            for g in groups:
                mixed = _contract(g, flat, g.table).mixed.reshape(g.size, g.n_classes, g.card, n_a)
                tables.append(np.einsum("gkca,gka->gac", mixed, g.class_weights(np.eye(n_a)))[..., None])
        return out

    # ------------------------------------------------------------------ factor expectations
    def _contractions(self, b: Belief) -> tuple[list[_Contraction], list[_Contraction]]:
        """Every group's log table contracted with its parents' marginals: transitions on slices 0..K-2, reward
        variables on slices 0..K-1, final terms on slice K-1."""
        if b.contractions is None:
            flat = _flat_marginals(b.mu)
            trans = [] if b.steps == 1 else [_contract(g, _flat_marginals(b.mu[:-1]), g.table)
                                             for g in self.transition_groups]
            last = _flat_marginals(b.mu[-1:])
            b.contractions = (trans, [_contract(g, flat, g.table) for g in self.reward_groups]
                              + [_contract(g, last, g.table) for g in self.final_groups])
        return b.contractions

    def _factors(self, b: Belief) -> tuple[list[_Term], list[_Term]]:
        """The factors with a state or intermediate child, and those with a reward variable as child, per group:
        the group, the class weights w (G, Kc, B), the expected log table per (class, child value) ``mixed`` (G, Kc,
        card, B), the child marginals (G, card, B) and the first of the group's B consecutive slices."""
        if self.m:
            return self._factors_with_intermediates(b)
        trans, rew = self._contractions(b)
        out = []
        for g, con in zip(self.transition_groups if trans else [], trans, strict=True):   # none on one slice
            child = b.mu[1:, g.outputs, :g.card].transpose(1, 2, 0)
            out.append((g, g.class_weights(b.q[:-1]), con.mixed.reshape(g.size, g.n_classes, g.card, -1), child, 0))
        rewards = []
        firsts = [0] * len(self.reward_groups) + [b.steps - 1] * len(self.final_groups)
        for g, con, first in zip(self.reward_groups + self.final_groups, rew, firsts, strict=True):
            child = _binary(b.y[first:, g.outputs]).transpose(1, 2, 0)
            rewards.append((g, g.class_weights(b.q[first:]), con.mixed.reshape(g.size, g.n_classes, 2, -1), child,
                            first))
        return out, rewards

    def _factors_with_intermediates(self, b: Belief) -> tuple[list[_Term], list[_Term]]:
        """``_factors`` of an MDP with intermediates: slice 0's per flat action (``Belief.origin``), then the
        transitions on slices 1..K-2, the intermediates and the reward terms on slices 1..K-1."""
        if b.contractions is None:
            cons: list[_Contraction] = []
            rew: list[_Contraction] = []
            if b.steps > 2:
                inner = _flat_marginals(b.mu[1:-1])
                cons = [_contract(g, inner, g.table) for g in self.transition_groups]
            if b.steps > 1:
                later = _flat_marginals(b.mu[1:])
                cons += [_contract(g, later, g.table) for g in self.inter_groups]
                rew = [_contract(g, later, g.table) for g in self.reward_groups]
            b.contractions = (cons, rew)
        cons, rew = b.contractions
        q0 = b.q[:1]
        out: list[_Term] = []
        if b.steps > 1:
            out += [(g, g.class_weights(q0), mixed, b.mu[1:2, g.outputs, :g.card].transpose(1, 2, 0), 0)
                    for g, mixed in zip(self.origin_groups[0], b.origin[0], strict=True)]
        groups = (self.transition_groups if b.steps > 2 else []) + (self.inter_groups if b.steps > 1 else [])
        for g, con in zip(groups, cons, strict=True):
            lag = 1 if g.outputs[0] < self.n_states else 0
            child = b.mu[1 + lag:, g.outputs, :g.card].transpose(1, 2, 0)
            out.append((g, g.class_weights(b.q[1:b.steps - lag]), con.mixed.reshape(g.size, g.n_classes, g.card, -1),
                        child, 1))
        rewards = [(g, g.class_weights(q0), mixed, _binary(b.y[:1, g.outputs]).transpose(1, 2, 0), 0)
                   for g, mixed in zip(self.origin_groups[1], b.origin[1], strict=True)]
        for g, con in zip(self.reward_groups if rew else [], rew, strict=True):
            rewards.append((g, g.class_weights(b.q[1:]), con.mixed.reshape(g.size, g.n_classes, 2, -1),
                            _binary(b.y[1:, g.outputs]).transpose(1, 2, 0), 1))
        return out, rewards

    def _chains(self, b: Belief) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray],
                                          tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The (prev, in, out) distributions of the same-slice gates (K, N_r, 2) each and of the cross-slice gates
        (K, 2) each."""
        s = _binary(b.s)
        prev = np.concatenate([_binary(np.ones((b.steps, 1))), s[:, :-1]], axis=1)
        c = _binary(b.c)
        return (prev, _binary(b.y), s), (c[:-1], s[:, -1], c[1:])

    def state_messages(self, b: Belief, slices: np.ndarray, colour: int) -> np.ndarray:
        """(T, n, C): for the state variables of ``colour`` on ``slices`` (T,), all >= 1, the sum over their factors
        of E[log f | value]: their own transitions (from slice t-1), their children's transitions and their reward
        variables (on slice t); with intermediates also their own factors and the intermediates reading them (on
        slice t), slice 0's transitions per flat action. Entries of other variables are partial sums."""
        own, readers, reward_readers, final_readers = self.colour_groups[colour]
        msg = np.zeros((len(slices), self.n, self.n_values))
        rows = np.flatnonzero(slices > 1) if self.m else np.arange(len(slices))
        before = slices[rows] - 1
        if rows.size:
            flat, q = _flat_marginals(b.mu[before]), b.q[before]
            for g in own:
                mixed = _contract(g, flat, g.table).mixed.reshape(g.size, g.n_classes, g.card, -1)
                msg[rows[:, None], g.outputs, :g.card] += np.einsum("gkcb,gkb->bgc", mixed, g.class_weights(q))
        if self.m:
            self._intermediate_messages(b, slices, colour, msg)
        inner = np.flatnonzero(slices < b.steps - 1)
        nxt = b.mu[slices[inner] + 1]
        msg[inner] += self._parent_messages(readers, b.mu[slices[inner]], b.q[slices[inner]],
                                            [nxt[:, g.outputs, :g.card].transpose(1, 2, 0) for g in readers])
        y = b.y[slices]
        msg += self._parent_messages(reward_readers, b.mu[slices], b.q[slices],
                                     [_binary(y[:, g.outputs]).transpose(1, 2, 0) for g in reward_readers])
        last = np.flatnonzero(slices == b.steps - 1)
        if final_readers and last.size:
            msg[last] += self._parent_messages(final_readers, b.mu[-1:], b.q[-1:],
                                               [_binary(b.y[-1:, g.outputs]).transpose(1, 2, 0)
                                                for g in final_readers])
        return msg

    def _intermediate_messages(self, b: Belief, slices: np.ndarray, colour: int, msg: np.ndarray) -> None:
        """Add to ``msg`` (T, n + m, C) the messages of an MDP with intermediates that ``state_messages`` does not
        compute otherwise: slice 0's transitions per flat action to slice 1, the colour's intermediates' own factors
        and the intermediates that read the colour (all on ``slices``)."""
        own, readers = self.colour_inters[colour]
        (first,) = np.nonzero(slices == 1)
        for g, mixed in zip(self.origin_groups[0], b.origin[0], strict=True):
            msg[first[:, None], g.outputs, :g.card] += np.einsum("gkcb,gkb->bgc", mixed, g.class_weights(b.q[:1]))
        mu, q = b.mu[slices], b.q[slices]
        flat = _flat_marginals(mu)
        for g in own:
            mixed = _contract(g, flat, g.table).mixed.reshape(g.size, g.n_classes, g.card, -1)
            msg[:, g.outputs, :g.card] += np.einsum("gkcb,gkb->bgc", mixed, g.class_weights(q))
        msg += self._parent_messages(readers, mu, q, [mu[:, g.outputs, :g.card].transpose(1, 2, 0) for g in readers])

    def _parent_messages(self, groups: list[_Group], mu: np.ndarray, q: np.ndarray,
                         children: list[np.ndarray]) -> np.ndarray:
        """(B, n, C): the sum over the ``groups``' factors of E[log f | parent value], for parent marginals ``mu``
        (B, n, C), actions ``q`` (B, N_a) and each group's child marginals (G, card, B); with the colour's parent the
        last of the right ones, only its entries are computed (the others are not needed)."""
        batch = mu.shape[0]
        d_flat = np.zeros(self.n * self.n_values * batch)
        if batch:
            flat = _flat_marginals(mu)
            for g, child in zip(groups, children, strict=True):
                if g.parent_cards:
                    w = g.class_weights(q)
                    d_mixed = (w[:, :, None, :] * child[:, None, :, :]).reshape(g.size, -1, batch)
                    if g.split < len(g.parent_cards):
                        _last_parent_grads(g, flat, d_mixed, self.n_values, d_flat)
                    else:
                        _contraction_grads(g, _contract(g, flat, g.table), d_mixed, d_flat)
        return d_flat.reshape(self.n, self.n_values, batch).transpose(2, 0, 1)

    def action_messages(self, b: Belief) -> np.ndarray:
        """(K, N_a): log prior plus every coupled factor's E[log f | action]."""
        msg = b.log_prior.copy()
        children, rewards = self._factors(b)
        for g, _, mixed, child, first in children + rewards:
            d_w = np.einsum("gkcb,gcb->gkb", mixed, child)
            msg[first:first + d_w.shape[2]] += d_w.reshape(-1, d_w.shape[2]).T @ g.classes.T
        return msg

    def reward_messages(self, b: Belief) -> np.ndarray:
        """(K, N, 2): each reward variable's factor and its gate (the final terms' variables before the last slice
        are constants: their entries are not used)."""
        msg = np.zeros(b.y.shape + (2,))
        for g, w, mixed, _, first in self._factors(b)[1]:
            msg[first:first + w.shape[2], g.outputs, :] += np.einsum("gkcb,gkb->bgc", mixed, w)
        (prev, _, out), _ = self._chains(b)
        return msg + np.einsum("tra,tro,rabo->trb", prev, out, self.same_gates)

    def same_chain_messages(self, b: Belief) -> np.ndarray:
        """(K, N_r, 2): gate k as output, gate k+1 as input, and the last one's cross-slice gate."""
        (prev, inp, out), (c_prev, _, c_out) = self._chains(b)
        msg = np.einsum("tra,trb,rabo->tro", prev, inp, self.same_gates)
        msg[:, :-1] += np.einsum("trb,tro,rabo->tra", inp[:, 1:], out[:, 1:], self.same_gates[1:])
        msg[:, -1] += np.einsum("ta,to,tabo->tb", c_prev, c_out, self.time_gates(b.steps))
        return msg

    def time_chain_messages(self, b: Belief) -> np.ndarray:
        """(K + 1, 2): each c_k's two gates (entries 0 and K unused)."""
        _, (prev, inp, out) = self._chains(b)
        gates = self.time_gates(b.steps)
        msg = np.zeros((b.steps + 1, 2))
        msg[1:] += np.einsum("ta,tb,tabo->to", prev, inp, gates)
        msg[:-1] += np.einsum("tb,to,tabo->ta", inp, out, gates)
        return msg

    # ------------------------------------------------------------------ updates and bound
    def update(self, b: Belief, block: Block) -> float:
        """Set the block's marginals to their coordinate-ascent optimum; returns the largest probability change."""
        if block.kind == "states":
            index = np.ix_(block.slices, block.variables)
            msg = self.state_messages(b, block.slices, block.colour)[:, block.variables]
            msg = np.where(self.valid[block.variables], msg, -np.inf)
            new = np.exp(msg - msg.max(axis=-1, keepdims=True))
            new /= new.sum(axis=-1, keepdims=True)
            change = float(np.abs(new - b.mu[index]).max(initial=0.0))
            b.mu[index] = new
            b.contractions = None
            return change
        if block.kind == "actions":
            msg = self.action_messages(b)
            new = np.exp(msg - msg.max(axis=1, keepdims=True))
            new /= new.sum(axis=1, keepdims=True)
            change = float(np.abs(new - b.q).max())
            b.q = new
            return change
        if block.kind == "rewards":
            msg = self.reward_messages(b)
            old, b.y = b.y, expit(msg[..., 1] - msg[..., 0])
            b.y[:-1, self.n_step_terms:] = 0.0
            return float(np.abs(b.y - old).max())
        if block.kind == "same_chain":
            msg = self.same_chain_messages(b)[:, block.parity::2]
            new = expit(msg[..., 1] - msg[..., 0])
            change = float(np.abs(new - b.s[:, block.parity::2]).max(initial=0.0))
            b.s[:, block.parity::2] = new
            return change
        free = np.array([k for k in range(1, b.steps) if k % 2 == block.parity], dtype=np.int64)
        msg = self.time_chain_messages(b)[free]
        new = expit(msg[:, 1] - msg[:, 0])
        change = float(np.abs(new - b.c[free]).max(initial=0.0))
        b.c[free] = new
        return change

    def elbo(self, b: Belief) -> float:
        """The evidence lower bound of the current marginals (nats): expected log factors plus entropies."""
        total = float((b.q * b.log_prior).sum())
        children, rewards = self._factors(b)
        for _, w, mixed, child, _ in children + rewards:
            total += float(np.einsum("gkcb,gkb,gcb->", mixed, w, child))
        (prev, inp, out), (c_prev, c_in, c_out) = self._chains(b)
        total += float(np.einsum("tra,trb,tro,rabo->", prev, inp, out, self.same_gates))
        total += float(np.einsum("ta,tb,to,tabo->", c_prev, c_in, c_out, self.time_gates(b.steps)))
        entropy = -float(xlogy(b.mu[1:], b.mu[1:]).sum()) - float(xlogy(b.q, b.q).sum())
        entropy += _binary_entropy(b.y) + _binary_entropy(b.s) + _binary_entropy(b.c[1:-1])
        return total + entropy


class MFVIAgent(EvidenceAgent[MeanFieldModel]):
    """MFVI-Bwd: the most probable first action of the mean-field posterior given the reward evidence."""

    name = "mfvi"
    supports_intermediates = True   # leaf=none (see ``__init__``)
    options = EvidenceAgent.options + (
        Option("iterations", int, 100, "maximum coordinate-ascent sweeps per inference (AISPFS mfvi_max_iter)",
               minimum=1),
        Option("starts", str, "prior", "where coordinate ascent starts: prior (the forward pass of the prior, as "
               "AISPFS starts from a neutral point) or plans (also from every constant plan 'a at every step'; the "
               "fixed point with the highest ELBO decides, N_a + 1 times the work)", choices=("prior", "plans")),
    )

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        if mdp.intermediates and self.config["leaf"] != "none":
            raise AgentError(f"agent mfvi: {mdp.name} has {mdp.n_intermediates} intermediate variables, which only "
                             f"leaf=none supports (got leaf={self.config['leaf']})")
        self.model = self.model_for(0)

    def build_model(self, evidence: EvidenceModel) -> MeanFieldModel:
        return MeanFieldModel(evidence)

    def infer(self, state: np.ndarray, steps: int, log_prior: np.ndarray, deadline: float | None,
              steps_after: int = 0) -> Inference:
        model = self.model_for(steps_after)
        n_a = self.mdp.n_actions
        starts: list[np.ndarray | None] = [None]
        if self.config["starts"] == "plans":
            plans = np.full((n_a, steps, n_a), _PLAN_FLOOR) + np.eye(n_a)[:, None, :]
            starts += list(plans / plans.sum(axis=2, keepdims=True))
        best: Inference | None = None
        sweeps = 0
        for start in starts:
            result = self._ascend(model, model.initial(state, log_prior, start), deadline)
            sweeps += result.sweeps
            if best is None or result.elbo > best.elbo:
                best = dataclasses.replace(result, converged=result.converged and (best is None or best.converged))
            if deadline is not None and time.monotonic() >= deadline:
                break
        assert best is not None
        return dataclasses.replace(best, sweeps=sweeps)

    def _ascend(self, model: MeanFieldModel, belief: Belief, deadline: float | None) -> Inference:
        """Coordinate ascent from ``belief`` until converged, ``iterations`` sweeps or the deadline."""
        blocks = model.blocks(belief.steps)
        sweeps, converged = 0, False
        while sweeps < int(self.config["iterations"]) and not converged:
            change = 0.0
            for block in blocks:
                change = max(change, model.update(belief, block))
                if deadline is not None and time.monotonic() >= deadline:
                    return Inference(belief.q, model.elbo(belief), sweeps + 1, False)
            sweeps += 1
            converged = change <= float(self.config["tol"])
        return Inference(belief.q, model.elbo(belief), sweeps, converged)
