"""Forward propagation of independent per-variable marginals (the product, or "factored frontier", approximation).

The belief over the state at lookahead step ``t`` is approximated by a product of per-variable marginals
``mu_t[i, v] ~ P(x_{t,i} = v)``; the action at step ``t`` is drawn from a distribution ``pi_t`` over the legal flat
actions, independent of the state (an open-loop, "conformant" action marginal). One step is

    mu_{t+1}[i, v] = sum_{pa, k} prod_j mu_t[pa_j(i), pa_j] * w_{t,i}[k] * T_i[pa, k, v],
    w_{t,i}[k]     = sum_{a : class_i(a) = k} pi_t[a],

and the expected reward of step ``t`` is ``sum_r sum_{pa, k} prod_j mu_t[pa_j(r), pa_j] w_{t,r}[k] table_r[pa, k]``.
The objective of a lookahead of ``K`` decisions is ``sum_{t<K} E_t`` (no terminal value). For a one-variable MDP,
or for variables that only read themselves with single-variable reward terms, this is exact.

Arrays: marginals ``mu`` are ``(B, n, C)`` with ``C`` the largest cardinality (entries beyond a variable's
cardinality are 0); action distributions ``pi`` are ``(B, N_a)``; ``B`` is a batch axis (first actions, restarts),
and a batch of size 1 broadcasts. Factors are grouped by shape (parent cardinalities, own cardinality) so that a step
is a handful of numpy calls per group; action classes are padded to the group's largest class count. The sum over
parent configurations is never done on the full joint of a factor's parents: the table is contracted with the joint
of its first parents by one matrix product, then with the joint of the others, so the work arrays stay near the
square root of the table's size. An action distribution shared by the whole batch (ARollout's uniform policy) is
mixed into the tables first, once per model.

Intermediate variables (``FactoredMDP.intermediates``, variables ``n + j`` of the same slice) get the rows
``n .. n + m - 1`` of the marginals: at every step, before the rewards and the next marginals are read,
``complete`` computes ``q(y_j)`` from the step's marginals and action distribution with the same product rule,
level by level (a level: intermediates whose parents are state variables or intermediates of lower levels), so
transitions and reward terms may read them. For a deterministic OR tree over independent inputs this is exact.
Without intermediates every computation is the one of a model without them.

``ForwardModel.value_and_grad`` adds the exact gradient of the objective with respect to every ``pi_t`` through a
hand-written reverse pass (used by the SOGBOFA-style planner).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from planner.mdp import FactoredMDP, RewardTerm

_PREMIXED_KEPT = 64   # action distributions whose premixed tables ForwardModel keeps


@dataclass(frozen=True)
class _Group:
    """Factors of one shape. ``outputs`` (G,) are the variables (transitions) or term indices (rewards) of the group.

    The d parent configurations are split into those of the first ``split`` parents (``L`` = ``left_size`` =
    prod(parent_cards[:split])) and those of the others (``R`` = ``right_size``); ``table`` is (G, L, R*W) with
    ``W`` = K*C for transitions (class-major, then value) and K for rewards.
    ``gather`` holds, for the left and the right parents, (m, G, Q) indices into the flattened marginals (n*C): the
    entry ``parent * C + value`` of the side's parent j (of m) in each of the side's Q configurations. ``classes``
    (N_a, G*K) is the one-hot map from flat actions to (factor, class).
    """

    outputs: np.ndarray
    parent_cards: tuple[int, ...]
    card: int
    n_classes: int
    split: int
    table: np.ndarray
    gather: tuple[np.ndarray, np.ndarray]
    classes: np.ndarray

    @property
    def size(self) -> int:
        return int(self.outputs.shape[0])

    @property
    def left_size(self) -> int:
        return int(self.gather[0].shape[2])

    @property
    def right_size(self) -> int:
        return int(self.gather[1].shape[2])

    @cached_property
    def parent_values(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """For the left and the right parents, per parent j of the side the flat indices (G, card_j) of its
        values: the entries of ``gather[side][j]`` at the configurations where only parent j is not 0."""
        out: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
        for side, gather, cards in zip(out, self.gather, (self.parent_cards[:self.split],
                                                          self.parent_cards[self.split:]), strict=True):
            for j, card in enumerate(cards):
                stride = int(np.prod(cards[j + 1:], dtype=np.int64))
                side.append(np.ascontiguousarray(gather[j][:, ::stride][:, :card]))
        return out

    def class_weights(self, pi: np.ndarray) -> np.ndarray:
        """``w`` (G, K, B) from ``pi`` (B, N_a)."""
        return (self.classes.T @ pi.T).reshape(self.size, self.n_classes, pi.shape[0])

    def premixed(self, pi: np.ndarray) -> np.ndarray:
        """The table averaged over the action classes under one action distribution ``pi`` (1, N_a):
        (G, L, R*max(C, 1))."""
        out = max(self.card, 1)
        table = self.table.reshape(self.size, self.left_size, self.right_size, self.n_classes, out)
        return np.einsum("glrkc,gk->glrc", table, self.class_weights(pi)[..., 0]).reshape(self.size, self.left_size, -1)


def _split_point(parent_cards: tuple[int, ...], width: int) -> int:
    """How many leading parents the matrix product with the table contracts: the split with the smallest work arrays
    (the gathered parent marginals of both sides, and the partial contraction R*W, written and read back)."""
    costs = [m * int(np.prod(parent_cards[:m], dtype=np.int64))
             + int(np.prod(parent_cards[m:], dtype=np.int64)) * (len(parent_cards) - m + 2 * width)
             for m in range(len(parent_cards) + 1)]
    return int(np.argmin(costs))


def _gather_indices(parents: np.ndarray, cards: tuple[int, ...], n_values: int) -> np.ndarray:
    """(m, G, Q): for factors with ``parents`` (G, m) of cardinalities ``cards``, the flat index ``parent * n_values +
    value`` of parent j in each of the Q = prod(cards) configurations (C order, the first parent slowest)."""
    values = np.indices(cards).reshape(len(cards), int(np.prod(cards, dtype=np.int64)))  # (m, Q)
    return parents.T[:, :, None] * n_values + values[:, None, :]


def _build_groups(mdp: FactoredMDP, factors: list[tuple[tuple[int, ...], np.ndarray, np.ndarray]],
                  cards: list[int], cardinality: np.ndarray | None = None) -> list[_Group]:
    """Group ``factors`` = [(parents, action_class, table)] by (parent cardinalities, output card); ``cards[f]`` is
    the output cardinality of factor f (0 for reward terms, whose table has no output axis); ``cardinality`` that
    of every variable a factor may read (default the state variables')."""
    cardinality = mdp.cardinality if cardinality is None else cardinality
    keys: dict[tuple[tuple[int, ...], int], list[int]] = {}
    for f, (factor_parents, _, _) in enumerate(factors):
        key = (tuple(int(cardinality[p]) for p in factor_parents), cards[f])
        keys.setdefault(key, []).append(f)
    groups = []
    n_a, n_values = mdp.n_actions, int(cardinality.max())
    for (parent_cards, card), members in sorted(keys.items()):
        n_classes = max(int(factors[f][2].shape[len(parent_cards)]) for f in members)
        size = int(np.prod(parent_cards, dtype=np.int64))
        out_card = max(card, 1)
        table = np.zeros((len(members), size, n_classes, out_card))
        classes = np.zeros((n_a, len(members), n_classes))
        for g, f in enumerate(members):
            _, action_class, tab = factors[f]
            k = tab.shape[len(parent_cards)]
            table[g, :, :k, :] = tab.reshape(size, k, out_card)
            classes[np.arange(n_a), g, action_class] = 1.0
        parents = np.array([factors[f][0] for f in members], dtype=np.int64).reshape(len(members), -1)
        split = _split_point(parent_cards, n_classes * out_card)
        gather = (_gather_indices(parents[:, :split], parent_cards[:split], n_values),
                  _gather_indices(parents[:, split:], parent_cards[split:], n_values))
        groups.append(_Group(
            outputs=np.array(members, dtype=np.int64), parent_cards=parent_cards, card=card,
            n_classes=n_classes, split=split, table=table.reshape(len(members), gather[0].shape[2], -1),
            gather=gather, classes=classes.reshape(n_a, len(members) * n_classes)))
    return groups


@dataclass
class _Contraction:
    """One group's table contracted with the parent marginals of a batch of B marginals (batch axis last).

    ``values`` are the gathered parent marginals of the left and the right parents, (m, G, Q, B) each (see
    ``_Group.gather``); ``joints`` their products over m, (G, L, B) and (G, R, B); ``partial`` (G, R, W', B) the table
    contracted with the left joint (W' the table's last axis over R); ``mixed`` (G, W', B) = sum over all parent
    configurations of joint * table.
    """

    values: tuple[np.ndarray, np.ndarray]
    joints: tuple[np.ndarray, np.ndarray]
    partial: np.ndarray
    mixed: np.ndarray


def _flat_marginals(mu: np.ndarray) -> np.ndarray:
    """``mu`` (B, n, C) as (n*C, B), the layout the groups gather from (a view of a contiguous ``mu``)."""
    return mu.reshape(mu.shape[0], -1).T


def _contract(group: _Group, flat: np.ndarray, table: np.ndarray) -> _Contraction:
    """Contract ``table`` (G, L, R*W'), the group's table or a premixed one, with the parent marginals ``flat``
    (n*C, B): one matrix product with the joint of the first ``split`` parents, then the joint of the others. The
    work arrays are about split*L + (d-split)*R + R*W' per factor and batch element instead of the full joint's L*R.
    """
    values = (flat[group.gather[0]], flat[group.gather[1]])                              # (m, G, Q, B)
    joints = (values[0].prod(axis=0), values[1].prod(axis=0))                            # (G, L, B), (G, R, B)
    g, b = group.size, flat.shape[1]
    partial = (np.swapaxes(table, 1, 2) @ joints[0]).reshape(g, group.right_size, -1, b)  # (G, R, W', B)
    mixed = (partial * joints[1][:, :, None, :]).sum(axis=1)                             # (G, W', B)
    return _Contraction(values, joints, partial, mixed)


def _mixed(group: _Group, flat: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``_contract(group, flat, table).mixed`` (G, W', B) alone, for the forward passes that keep no tape: the same
    numbers with less work (the joints built by outer products from each parent's values instead of gathered per
    configuration, and a right side without parents, a joint of ones, skipped)."""
    g, b = group.size, flat.shape[1]
    left, right = group.parent_values
    partial = np.swapaxes(table, 1, 2) @ _joint(flat, left, g)                            # (G, R*W', B)
    if not right:
        return partial
    return (partial.reshape(g, group.right_size, -1, b) * _joint(flat, right, g)[:, :, None, :]).sum(axis=1)


def _joint(flat: np.ndarray, parents: list[np.ndarray], g: int) -> np.ndarray:
    """The joint (G, Q, B) of one side's parents (``_Group.parent_values``) under the marginals ``flat`` (n*C, B),
    configurations in C order: outer products, the first parent's factor first, so every entry is the product of
    ``_contract``'s in the same order (ones (G, 1, B) for a side without parents)."""
    if not parents:
        return np.ones((g, 1, flat.shape[1]))
    joint = flat[parents[0]]                                                               # (G, c_0, B)
    for values in parents[1:]:
        joint = (joint[:, :, None, :] * flat[values][:, None, :, :]).reshape(g, -1, flat.shape[1])
    return joint


def _leave_one_out(values: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(m, G, Q, B): for every j, ``scale`` (G, Q, B) times the product of ``values`` (m, G, Q, B) over the parents
    other than j (products before j left to right, then the ones after j right to left; no division)."""
    out = np.empty_like(values)
    out[0] = 1.0
    for j in range(1, values.shape[0]):
        np.multiply(out[j - 1], values[j - 1], out=out[j])
    after = scale
    for j in range(values.shape[0] - 1, -1, -1):
        out[j] *= after
        if j:
            after = after * values[j]
    return out


def _contraction_grads(group: _Group, con: _Contraction, d_mixed: np.ndarray, d_flat: np.ndarray) -> None:
    """Accumulate into ``d_flat`` (n*C*B,), the gradient w.r.t. the flattened marginals (n*C, B), the gradient of
    sum(d_mixed * con.mixed) for a contraction ``con`` of the group's own table; ``d_mixed`` is (G, W, B)."""
    g, b = group.size, d_mixed.shape[2]
    d_right = (con.partial * d_mixed[:, None, :, :]).sum(axis=2)                         # (G, R, B)
    outer = (con.joints[1][:, :, None, :] * d_mixed[:, None, :, :]).reshape(g, -1, b)            # (G, R*W, B)
    d_left = group.table @ outer                                                         # (G, L, B)
    for gather, values, d_joint in zip(group.gather, con.values, (d_left, d_right), strict=True):
        if gather.shape[0]:
            weights = _leave_one_out(values, d_joint)                                    # (m, G, Q, B)
            index = (gather[..., None] * b + np.arange(b)).ravel()
            d_flat += np.bincount(index, weights.ravel(), minlength=d_flat.shape[0])


@dataclass
class Tape:
    """What the forward pass keeps for the reverse pass: per step, marginals, action distributions, and every
    reward and transition group's contraction."""

    mus: list[np.ndarray]
    pis: list[np.ndarray]
    rewards: list[list[_Contraction]]
    transitions: list[list[_Contraction]]
    final: list[_Group]
    intermediates: list[list[list[_Contraction]]] = field(default_factory=list)  # per step, level, group

    def reward_groups(self, model: ForwardModel, t: int) -> list[_Group]:
        """The reward groups read at step ``t``: the model's, plus the final ones at the last step."""
        return model.reward_groups + self.final if t == len(self.pis) - 1 else model.reward_groups


class ForwardModel:
    """Per-MDP grouped tables for the product-approximation forward pass (built once, reused every decision)."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        cards = mdp.extended_cardinality
        self.n_rows = mdp.n_states + mdp.n_intermediates
        self.n_values = int(cards.max())
        self.transition_groups = _build_groups(
            mdp, [(tr.parents, tr.action_class, tr.table) for tr in mdp.transitions],
            [int(c) for c in mdp.cardinality], cards)
        self.reward_groups = _build_groups(
            mdp, [(term.parents, term.action_class, term.table) for term in mdp.rewards], [0] * len(mdp.rewards),
            cards)
        self.intermediate_levels = _intermediate_levels(mdp)
        self._premixed: dict[bytes, tuple[list[np.ndarray], list[np.ndarray], list[list[np.ndarray]]]] = {}

    # ------------------------------------------------------------------ helpers
    def point_marginals(self, state: np.ndarray) -> np.ndarray:
        """The delta marginals of a known state: (1, n + m, C) (the intermediates' rows 0 until ``complete``)."""
        mu = np.zeros((1, self.n_rows, self.n_values))
        mu[0, np.arange(self.mdp.n_states), state] = 1.0
        return mu

    def step_work(self) -> int:
        """Entries of one step's action-averaged tables (``premixed_tables``: every transition, reward and
        intermediate group's (G, L, R*max(C, 1))): the multiply-adds of a step of the forward pass per batch element
        under one shared policy, the unit of THTS's ``rollout_work``."""
        groups = [*self.transition_groups, *self.reward_groups,
                  *(group for level in self.intermediate_levels for group in level)]
        return sum(g.size * g.left_size * g.right_size * max(g.card, 1) for g in groups)

    def uniform_policy(self) -> np.ndarray:
        """The uniform distribution over the legal flat actions: (1, N_a)."""
        return np.full((1, self.mdp.n_actions), 1.0 / self.mdp.n_actions)

    def premixed_tables(self, pi: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray], list[list[np.ndarray]]]:
        """Every transition group's (G, L, R*C), reward group's (G, L, R) and intermediate group's (per level)
        table averaged over the action classes under one distribution ``pi`` (1, N_a); the tables of the last
        ``_PREMIXED_KEPT`` such ``pi`` are kept (ARollout's uniform policy is mixed once per model, the steps of a
        rollout policy planned per decision once per decision)."""
        key = pi.tobytes()
        mixed = self._premixed.get(key)
        if mixed is None:
            if len(self._premixed) >= _PREMIXED_KEPT:
                self._premixed.clear()
            mixed = self._premixed[key] = ([g.premixed(pi) for g in self.transition_groups],
                                           [g.premixed(pi) for g in self.reward_groups],
                                           [[g.premixed(pi) for g in level] for level in self.intermediate_levels])
        return mixed

    def complete(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """``mu`` (B|1, n + m, C) with the intermediates' rows computed from its state rows under ``pi`` (B|1, N_a):
        (max(B), n + m, C); ``mu`` itself when the MDP has no intermediates."""
        if not self.intermediate_levels:
            return mu
        if pi.shape[0] != 1:
            return self._complete_taped(mu, pi)[0]
        out = np.array(np.broadcast_to(mu, (mu.shape[0],) + mu.shape[1:]))
        for level, tables in zip(self.intermediate_levels, self.premixed_tables(pi)[2], strict=True):
            flat = np.ascontiguousarray(_flat_marginals(out))                 # row gathers from a contiguous copy
            for group, table in zip(level, tables, strict=True):
                out[:, group.outputs, :group.card] = _mixed(group, flat, table).transpose(2, 0, 1)
        return out

    def _complete_taped(self, mu: np.ndarray, pi: np.ndarray) -> tuple[np.ndarray, list[list[_Contraction]]]:
        """``complete`` under per-element ``pi`` (B, N_a), and every intermediate group's contraction (per level)."""
        b = max(mu.shape[0], pi.shape[0])
        out = np.array(np.broadcast_to(mu, (b,) + mu.shape[1:]))
        taped = []
        for level in self.intermediate_levels:
            flat = _flat_marginals(out)
            cons = [_contract(group, flat, group.table) for group in level]
            for group, con in zip(level, cons, strict=True):
                out[:, group.outputs, :group.card] = _next_of(group, con, pi)
            taped.append(cons)
        return out, taped

    # ------------------------------------------------------------------ one step
    def expected_reward(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """E[R(s_t, a_t)] under the product of ``mu`` (B|1, n + m, C) and ``pi`` (B|1, N_a): shape (B,)."""
        return self._expected_reward(self.complete(mu, pi), pi)

    def _expected_reward(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """``expected_reward`` of completed marginals ``mu``."""
        flat = np.ascontiguousarray(_flat_marginals(mu))                      # row gathers from a contiguous copy
        total = np.zeros(max(mu.shape[0], pi.shape[0]))
        if pi.shape[0] == 1:
            for group, table in zip(self.reward_groups, self.premixed_tables(pi)[1], strict=True):
                total = total + _mixed(group, flat, table).sum(axis=(0, 1))
            return total
        for group in self.reward_groups:
            total = total + _reward_of(group, _contract(group, flat, group.table), pi)
        return total

    def step(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """The next marginals (B, n + m, C) from ``mu`` (B|1, n + m, C) and ``pi`` (B|1, N_a) (the intermediates'
        rows of the result 0 until ``complete``)."""
        return self._step(self.complete(mu, pi), pi)

    def _step(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """``step`` from completed marginals ``mu``: a (B, n + m, C) view of an array laid out (n + m, C, B), whose
        ``_flat_marginals`` is contiguous."""
        flat = np.ascontiguousarray(_flat_marginals(mu))                      # row gathers from a contiguous copy
        layout = np.zeros((self.n_rows, self.n_values, max(mu.shape[0], pi.shape[0])))
        nxt = layout.transpose(2, 0, 1)
        if pi.shape[0] == 1:
            for group, table in zip(self.transition_groups, self.premixed_tables(pi)[0], strict=True):
                layout[group.outputs, :group.card] = _mixed(group, flat, table)
            return nxt
        for group in self.transition_groups:
            nxt[:, group.outputs, :group.card] = _next_of(group, _contract(group, flat, group.table), pi)
        return nxt

    def final_groups(self, terms: tuple[RewardTerm, ...]) -> list[_Group]:
        """Reward groups of extra terms read at the last step only (a leaf value, ``planner.agents.leaf``)."""
        return _build_groups(self.mdp, [(t.parents, t.action_class, t.table) for t in terms], [0] * len(terms),
                             self.mdp.extended_cardinality)

    # ------------------------------------------------------------------ whole lookahead
    def rollout(self, mu0: np.ndarray, pis: list[np.ndarray], final: list[_Group] | None = None) -> np.ndarray:
        """Expected accumulated reward (B,) of ``len(pis)`` decisions from ``mu0`` with action distributions ``pis``
        (each (B|1, N_a)), plus the expected ``final`` rewards (``final_groups``) at the last decision."""
        mu = mu0
        value = np.zeros(1)
        for t, pi in enumerate(pis):
            mu = self.complete(mu, pi)
            value = value + self._expected_reward(mu, pi)
            if t + 1 < len(pis):
                mu = self._step(mu, pi)
        flat = _flat_marginals(mu)
        for group in final or []:
            value = value + _reward_of(group, _contract(group, flat, group.table), pis[-1])
        return value

    def value_and_grad(self, mu0: np.ndarray, pis: np.ndarray, final: list[_Group] | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Objective (B,) and its gradient (K, B, N_a) w.r.t. ``pis`` (K, B, N_a), from ``mu0`` (1, n, C), with the
        ``final`` reward groups at the last decision."""
        tape = self._forward(mu0, pis, final or [])
        values = np.sum([sum((_reward_of(g, con, tape.pis[t])
                              for g, con in zip(tape.reward_groups(self, t), cons, strict=True)),
                             np.zeros(pis.shape[1])) for t, cons in enumerate(tape.rewards)], axis=0)
        return values, self._backward(tape)

    def _forward(self, mu0: np.ndarray, pis: np.ndarray, final: list[_Group]) -> Tape:
        k_steps, b = pis.shape[:2]
        tape = Tape([mu0], list(pis), [], [], final)
        for t in range(k_steps):
            if self.intermediate_levels:
                tape.mus[t], taped = self._complete_taped(tape.mus[t], pis[t])
                tape.intermediates.append(taped)
            flat, pi = _flat_marginals(tape.mus[t]), pis[t]
            tape.rewards.append([_contract(g, flat, g.table) for g in tape.reward_groups(self, t)])
            if t + 1 == k_steps:
                break
            nxt = np.zeros((b,) + mu0.shape[1:])
            contractions = []
            for group in self.transition_groups:
                con = _contract(group, flat, group.table)
                nxt[:, group.outputs, :group.card] = _next_of(group, con, pi)
                contractions.append(con)
            tape.transitions.append(contractions)
            tape.mus.append(nxt)
        return tape

    def _backward(self, tape: Tape) -> np.ndarray:
        k_steps = len(tape.pis)
        grads = np.zeros((k_steps,) + tape.pis[0].shape)
        d_next: np.ndarray | None = None
        for t in range(k_steps - 1, -1, -1):
            pi = tape.pis[t]
            b = pi.shape[0]
            d_flat = np.zeros(tape.mus[t].size) if t > 0 or tape.intermediates else None   # (n*C*B,)
            for group, con in zip(tape.reward_groups(self, t), tape.rewards[t], strict=True):
                grads[t] += con.mixed.reshape(-1, con.mixed.shape[2]).T @ group.classes.T
                if d_flat is not None and group.parent_cards:
                    _contraction_grads(group, con, group.class_weights(pi), d_flat)
            if d_next is not None:
                for group, con in zip(self.transition_groups, tape.transitions[t], strict=True):
                    d_out = d_next[:, group.outputs, :group.card].transpose(1, 2, 0)       # (G, C, B)
                    mixed = con.mixed.reshape(group.size, group.n_classes, group.card, -1)
                    d_w = (mixed * d_out[:, None, :, :]).sum(axis=2)                       # (G, K, B)
                    grads[t] += d_w.reshape(-1, b).T @ group.classes.T
                    if d_flat is not None and group.parent_cards:
                        w = group.class_weights(pi)                                        # (G, K, B)
                        d_mixed = (w[:, :, None, :] * d_out[:, None, :, :]).reshape(group.size, -1, b)
                        _contraction_grads(group, con, d_mixed, d_flat)
            if tape.intermediates and d_flat is not None:
                self._intermediate_grads(tape.intermediates[t], pi, d_flat, grads[t])
            d_next = None if d_flat is None or t == 0 else d_flat.reshape(-1, b).T.reshape(b, -1, self.n_values)
        return grads


    def _intermediate_grads(self, taped: list[list[_Contraction]], pi: np.ndarray, d_flat: np.ndarray,
                            grads: np.ndarray) -> None:
        """Push the gradient w.r.t. the intermediates' rows of one step's marginals (in ``d_flat`` (n*C*B,), the
        layout of ``_flat_marginals``) into ``grads`` (B, N_a) and into the rows of their parents, the highest level
        first (its parents' rows are complete once every higher level has added to them)."""
        b = pi.shape[0]
        d3 = d_flat.reshape(self.n_rows, self.n_values, b)                                   # a view of d_flat
        for level, cons in zip(reversed(self.intermediate_levels), reversed(taped), strict=True):
            for group, con in zip(level, cons, strict=True):
                d_out = d3[group.outputs, :group.card, :]                                     # (G, C, B)
                mixed = con.mixed.reshape(group.size, group.n_classes, group.card, -1)
                d_w = (mixed * d_out[:, None, :, :]).sum(axis=2)                              # (G, K, B)
                grads += d_w.reshape(-1, b).T @ group.classes.T
                if group.parent_cards:
                    w = group.class_weights(pi)
                    d_mixed = (w[:, :, None, :] * d_out[:, None, :, :]).reshape(group.size, -1, b)
                    _contraction_grads(group, con, d_mixed, d_flat)


def _intermediate_levels(mdp: FactoredMDP) -> list[list[_Group]]:
    """The intermediates grouped by level (0: every parent a state variable; else 1 + the highest level among
    their intermediate parents), each level's groups with ``outputs`` the intermediates' rows ``n + j``."""
    n, levels = mdp.n_states, []
    level_of: list[int] = []
    for tr in mdp.intermediates:
        level_of.append(1 + max((level_of[p - n] for p in tr.parents if p >= n), default=-1))
    for level in range(max(level_of, default=-1) + 1):
        members = [j for j, lv in enumerate(level_of) if lv == level]
        factors = [(mdp.intermediates[j].parents, mdp.intermediates[j].action_class, mdp.intermediates[j].table)
                   for j in members]
        cards = [int(mdp.extended_cardinality[n + j]) for j in members]
        rows = np.array([n + j for j in members], dtype=np.int64)
        levels.append([replace(g, outputs=rows[g.outputs]) for g in _build_groups(mdp, factors, cards,
                                                                                   mdp.extended_cardinality)])
    return levels


def _reward_of(group: _Group, con: _Contraction, pi: np.ndarray) -> np.ndarray:
    """A reward group's expected reward (B,) from its contraction (mixed (G, K, B|1)) and ``pi`` (B, N_a)."""
    return (con.mixed * group.class_weights(pi)).sum(axis=(0, 1))


def _next_of(group: _Group, con: _Contraction, pi: np.ndarray) -> np.ndarray:
    """A transition group's next-value marginals (B, G, C) from its contraction (mixed (G, K*C, B|1)) and ``pi``
    (B, N_a)."""
    mixed = con.mixed.reshape(group.size, group.n_classes, group.card, -1)
    return (mixed * group.class_weights(pi)[:, :, None, :]).sum(axis=1).transpose(2, 0, 1)


def project_simplex(x: np.ndarray) -> np.ndarray:
    """Euclidean projection of every row of ``x`` (..., N) onto the probability simplex."""
    n = x.shape[-1]
    srt = -np.sort(-x, axis=-1)
    cum = np.cumsum(srt, axis=-1) - 1.0
    ks = np.arange(1, n + 1)
    cond = srt - cum / ks > 0
    rho = n - 1 - np.argmax(cond[..., ::-1], axis=-1)
    theta = np.take_along_axis(cum, rho[..., None], axis=-1) / (rho[..., None] + 1)
    return np.maximum(x - theta, 0.0)
