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

``ForwardModel.value_and_grad`` adds the exact gradient of the objective with respect to every ``pi_t`` through a
hand-written reverse pass (used by the SOGBOFA-style planner).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.mdp import FactoredMDP


@dataclass(frozen=True)
class _Group:
    """Factors of one shape. ``outputs`` (G,) are the variables (transitions) or term indices (rewards) of the group.

    ``parents`` (G, d). The parent configurations are split into the first ``split`` parents (``L`` =
    ``left_size`` = prod(parent_cards[:split]) configurations) and the others (``R`` = ``right_size``); ``table`` is
    (G, L, R*W) with ``W`` = ``width`` = K*C for transitions (class-major, then value) and K for rewards. ``classes``
    (N_a, G*K) is the one-hot map from flat actions to (factor, class); ``scatter`` (n, G*d) the one-hot map from
    (factor, parent position) to the parent variable.
    """

    outputs: np.ndarray
    parents: np.ndarray
    parent_cards: tuple[int, ...]
    card: int
    n_classes: int
    split: int
    table: np.ndarray
    classes: np.ndarray
    scatter: np.ndarray

    @property
    def size(self) -> int:
        return int(self.outputs.shape[0])

    @property
    def width(self) -> int:
        return self.n_classes * max(self.card, 1)

    @property
    def left_size(self) -> int:
        return int(np.prod(self.parent_cards[:self.split], dtype=np.int64))

    @property
    def right_size(self) -> int:
        return int(np.prod(self.parent_cards[self.split:], dtype=np.int64))

    def class_weights(self, pi: np.ndarray) -> np.ndarray:
        """``w`` (B, G, K) from ``pi`` (B, N_a)."""
        return (pi @ self.classes).reshape(pi.shape[0], self.size, self.n_classes)

    def premixed(self, pi: np.ndarray) -> np.ndarray:
        """The table averaged over the action classes under one action distribution ``pi`` (1, N_a):
        (G, L, R*max(C, 1))."""
        out = max(self.card, 1)
        table = self.table.reshape(self.size, self.left_size, self.right_size, self.n_classes, out)
        return np.einsum("glrkc,gk->glrc", table, self.class_weights(pi)[0]).reshape(self.size, self.left_size, -1)


def _split_point(parent_cards: tuple[int, ...], width: int) -> int:
    """How many leading parents the matrix product with the table contracts: the split with the smallest work arrays
    (left joint L, right joint R and the partial contraction R*W, which is also written and read back)."""
    costs = [int(np.prod(parent_cards[:m], dtype=np.int64)) + int(np.prod(parent_cards[m:], dtype=np.int64))
             * (2 * width + 1) for m in range(len(parent_cards) + 1)]
    return int(np.argmin(costs))


def _build_groups(mdp: FactoredMDP, factors: list[tuple[tuple[int, ...], np.ndarray, np.ndarray]],
                  cards: list[int]) -> list[_Group]:
    """Group ``factors`` = [(parents, action_class, table)] by (parent cardinalities, output card); ``cards[f]`` is
    the output cardinality of factor f (0 for reward terms, whose table has no output axis)."""
    keys: dict[tuple[tuple[int, ...], int], list[int]] = {}
    for f, (parents, _, _) in enumerate(factors):
        key = (tuple(int(mdp.cardinality[p]) for p in parents), cards[f])
        keys.setdefault(key, []).append(f)
    groups = []
    n_a = mdp.n_actions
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
        scatter = np.zeros((mdp.n_states, parents.size))
        scatter[parents.ravel(), np.arange(parents.size)] = 1.0
        split = _split_point(parent_cards, n_classes * out_card)
        left = int(np.prod(parent_cards[:split], dtype=np.int64))
        groups.append(_Group(
            outputs=np.array(members, dtype=np.int64), parents=parents, parent_cards=parent_cards, card=card,
            n_classes=n_classes, split=split, table=table.reshape(len(members), left, -1),
            classes=classes.reshape(n_a, len(members) * n_classes), scatter=scatter))
    return groups


@dataclass
class _Contraction:
    """One group's tables contracted with the parent marginals of a batch of B marginals.

    ``parts`` (each (G, B, c_j)) are the parent marginals; ``left`` and ``right`` the prefix outer products of the
    parents before and after the split (element j is (G, B, product of the side's first j cards), the last is the
    side's joint, (G, B, L) and (G, B, R)); ``partial`` (G, B, R, W') the left joint contracted with the table (W' its
    last axis over R); ``mixed`` (G, B, W') = sum over all parent configurations of joint * table.
    """

    parts: list[np.ndarray]
    left: list[np.ndarray]
    right: list[np.ndarray]
    partial: np.ndarray
    mixed: np.ndarray


def _prefixes(parts: list[np.ndarray], g: int, b: int) -> list[np.ndarray]:
    """Prefix outer products of ``parts`` (each (G, B, c_j)): element j is (G, B, prod(c[:j])), the last the joint."""
    prefixes = [np.ones((g, b, 1))]
    for p in parts:
        prefixes.append((prefixes[-1][..., :, None] * p[..., None, :]).reshape(g, b, -1))
    return prefixes


def _contract(group: _Group, mu: np.ndarray, table: np.ndarray) -> _Contraction:
    """Contract ``table`` (G, L, R*W'), the group's table or a premixed one, with the parent marginals of ``mu``
    (B, n, C): one matrix product with the joint of the first ``split`` parents, then the joint of the others. The
    work arrays are about L + R*W' per factor and batch element instead of the full joint's L*R."""
    g, b = group.size, mu.shape[0]
    gathered = np.swapaxes(mu, 0, 1)[group.parents]                                       # (G, d, B, C)
    parts = [gathered[:, j, :, :c] for j, c in enumerate(group.parent_cards)]
    left = _prefixes(parts[:group.split], g, b)
    right = _prefixes(parts[group.split:], g, b)
    partial = (left[-1] @ table).reshape(g, b, group.right_size, -1)                      # (G, B, R, W')
    mixed = (right[-1][:, :, None, :] @ partial)[:, :, 0, :]                               # (G, B, W')
    return _Contraction(parts, left, right, partial, mixed)


def _side_grads(parts: list[np.ndarray], prefixes: list[np.ndarray], d_joint: np.ndarray) -> list[np.ndarray]:
    """Gradients (each (G, B, c_j)) of sum(d_joint * joint) w.r.t. ``parts``, ``joint`` (G, B, prod c) being their
    outer product (``prefixes[-1]``): for part j, ``d_joint`` reshaped (G, B, prefix_j, c_j, suffix_j) contracted
    with the outer product of the parts before j (``prefixes[j]``) and of the parts after j (built right to left)."""
    g, b = d_joint.shape[:2]
    grads: list[np.ndarray] = []
    suffix = np.ones((g, b, 1))
    for j in range(len(parts) - 1, -1, -1):
        c, pre = parts[j].shape[-1], prefixes[j].shape[-1]
        left = (prefixes[j][:, :, None, :] @ d_joint.reshape(g, b, pre, -1))[:, :, 0, :]  # (G, B, c*suffix)
        grads.insert(0, (left.reshape(g, b, c, -1) @ suffix[..., None])[..., 0])
        suffix = (parts[j][..., :, None] * suffix[..., None, :]).reshape(g, b, -1)
    return grads


def _contraction_grads(group: _Group, con: _Contraction, d_mixed: np.ndarray, d_mu: np.ndarray) -> None:
    """Accumulate into ``d_mu`` (B, n, C) the gradient of sum(d_mixed * con.mixed) w.r.t. the parent marginals, for a
    contraction ``con`` of the group's own table; ``d_mixed`` is (G, B, W)."""
    g, b = d_mixed.shape[:2]
    d_right = (con.partial @ d_mixed[..., None])[..., 0]                                  # (G, B, R)
    outer = (con.right[-1][..., :, None] * d_mixed[..., None, :]).reshape(g, b, -1)       # (G, B, R*W)
    d_left = outer @ np.swapaxes(group.table, 1, 2)                                       # (G, B, L)
    grads = (_side_grads(con.parts[:group.split], con.left, d_left)
             + _side_grads(con.parts[group.split:], con.right, d_right))
    stacked = np.zeros((g, len(grads), b, d_mu.shape[2]))
    for j, grad in enumerate(grads):
        stacked[:, j, :, :grad.shape[-1]] = grad
    d_mu += np.swapaxes((group.scatter @ stacked.reshape(len(group.scatter[0]), -1)).reshape(-1, b, d_mu.shape[2]),
                        0, 1)


@dataclass
class Tape:
    """What the forward pass keeps for the reverse pass: per step, marginals, action distributions, and every
    reward and transition group's contraction."""

    mus: list[np.ndarray]
    pis: list[np.ndarray]
    rewards: list[list[_Contraction]]
    transitions: list[list[_Contraction]]


class ForwardModel:
    """Per-MDP grouped tables for the product-approximation forward pass (built once, reused every decision)."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        self.n_values = int(mdp.cardinality.max())
        self.transition_groups = _build_groups(
            mdp, [(tr.parents, tr.action_class, tr.table) for tr in mdp.transitions],
            [int(c) for c in mdp.cardinality])
        self.reward_groups = _build_groups(
            mdp, [(term.parents, term.action_class, term.table) for term in mdp.rewards], [0] * len(mdp.rewards))
        self._premixed_for: bytes | None = None
        self._premixed: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])

    # ------------------------------------------------------------------ helpers
    def point_marginals(self, state: np.ndarray) -> np.ndarray:
        """The delta marginals of a known state: (1, n, C)."""
        mu = np.zeros((1, self.mdp.n_states, self.n_values))
        mu[0, np.arange(self.mdp.n_states), state] = 1.0
        return mu

    def uniform_policy(self) -> np.ndarray:
        """The uniform distribution over the legal flat actions: (1, N_a)."""
        return np.full((1, self.mdp.n_actions), 1.0 / self.mdp.n_actions)

    def premixed_tables(self, pi: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Every transition group's (G, L, R*C) and reward group's (G, L, R) table averaged over the action classes
        under one distribution ``pi`` (1, N_a); the last such ``pi``'s tables are kept (ARollout's uniform policy is
        mixed once per model)."""
        key = pi.tobytes()
        if key != self._premixed_for:
            self._premixed = ([g.premixed(pi) for g in self.transition_groups],
                              [g.premixed(pi) for g in self.reward_groups])
            self._premixed_for = key
        return self._premixed

    # ------------------------------------------------------------------ one step
    def expected_reward(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """E[R(s_t, a_t)] under the product of ``mu`` (B|1, n, C) and ``pi`` (B|1, N_a): shape (B,)."""
        total = np.zeros(max(mu.shape[0], pi.shape[0]))
        if pi.shape[0] == 1:
            for group, table in zip(self.reward_groups, self.premixed_tables(pi)[1]):
                total = total + _contract(group, mu, table).mixed.sum(axis=(0, 2))
            return total
        for group in self.reward_groups:
            mixed = np.swapaxes(_contract(group, mu, group.table).mixed, 0, 1)              # (B|1, G, K)
            total = total + (mixed * group.class_weights(pi)).sum(axis=(1, 2))
        return total

    def step(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """The next marginals (B, n, C) from ``mu`` (B|1, n, C) and ``pi`` (B|1, N_a)."""
        b = max(mu.shape[0], pi.shape[0])
        nxt = np.zeros((b, self.mdp.n_states, self.n_values))
        if pi.shape[0] == 1:
            for group, table in zip(self.transition_groups, self.premixed_tables(pi)[0]):
                nxt[:, group.outputs, :group.card] = np.swapaxes(_contract(group, mu, table).mixed, 0, 1)
            return nxt
        for group in self.transition_groups:
            nxt[:, group.outputs, :group.card] = _mix_classes(group, _contract(group, mu, group.table), pi)
        return nxt

    # ------------------------------------------------------------------ whole lookahead
    def rollout(self, mu0: np.ndarray, pis: list[np.ndarray]) -> np.ndarray:
        """Expected accumulated reward (B,) of ``len(pis)`` decisions from ``mu0`` with action distributions ``pis``
        (each (B|1, N_a))."""
        mu = mu0
        value = np.zeros(1)
        for t, pi in enumerate(pis):
            value = value + self.expected_reward(mu, pi)
            if t + 1 < len(pis):
                mu = self.step(mu, pi)
        return value

    def value_and_grad(self, mu0: np.ndarray, pis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Objective (B,) and its gradient (K, B, N_a) w.r.t. ``pis`` (K, B, N_a), from ``mu0`` (1, n, C)."""
        tape = self._forward(mu0, pis)
        values = np.sum([self._reward_value(tape, t) for t in range(len(pis))], axis=0)
        return values, self._backward(tape)

    def _forward(self, mu0: np.ndarray, pis: np.ndarray) -> Tape:
        k_steps, b = pis.shape[:2]
        tape = Tape([mu0], list(pis), [], [])
        for t in range(k_steps):
            mu, pi = tape.mus[t], pis[t]
            tape.rewards.append([_contract(g, mu, g.table) for g in self.reward_groups])
            if t + 1 == k_steps:
                break
            nxt = np.zeros((b,) + mu0.shape[1:])
            contractions = []
            for group in self.transition_groups:
                con = _contract(group, mu, group.table)
                nxt[:, group.outputs, :group.card] = _mix_classes(group, con, pi)
                contractions.append(con)
            tape.transitions.append(contractions)
            tape.mus.append(nxt)
        return tape

    def _reward_value(self, tape: Tape, t: int) -> np.ndarray:
        pi = tape.pis[t]
        total = np.zeros(pi.shape[0])
        for group, con in zip(self.reward_groups, tape.rewards[t]):
            total = total + (np.swapaxes(con.mixed, 0, 1) * group.class_weights(pi)).sum(axis=(1, 2))
        return total

    def _backward(self, tape: Tape) -> np.ndarray:
        k_steps = len(tape.pis)
        grads = np.zeros((k_steps,) + tape.pis[0].shape)
        d_next: np.ndarray | None = None
        for t in range(k_steps - 1, -1, -1):
            mu, pi = tape.mus[t], tape.pis[t]
            b = pi.shape[0]
            d_mu = np.zeros_like(mu) if t > 0 else None
            for group, con in zip(self.reward_groups, tape.rewards[t]):
                grads[t] += np.swapaxes(con.mixed, 0, 1).reshape(con.mixed.shape[1], -1) @ group.classes.T
                if d_mu is not None and group.parent_cards:
                    _contraction_grads(group, con, np.swapaxes(group.class_weights(pi), 0, 1), d_mu)
            if d_next is not None:
                for group, con in zip(self.transition_groups, tape.transitions[t]):
                    d_out = d_next[:, group.outputs, :group.card]                          # (B, G, C)
                    mixed = np.broadcast_to(con.mixed.reshape(group.size, -1, group.n_classes, group.card),
                                            (group.size, b, group.n_classes, group.card))
                    d_w = np.einsum("gbkc,bgc->bgk", mixed, d_out)
                    grads[t] += d_w.reshape(b, -1) @ group.classes.T
                    if d_mu is not None and group.parent_cards:
                        w = group.class_weights(pi)
                        d_mixed = (w[..., :, None] * d_out[..., None, :]).reshape(b, group.size, -1)
                        _contraction_grads(group, con, np.swapaxes(d_mixed, 0, 1), d_mu)
            d_next = d_mu
        return grads


def _mix_classes(group: _Group, con: _Contraction, pi: np.ndarray) -> np.ndarray:
    """A transition group's next-value marginals (B, G, C) from its contraction (mixed (G, B|1, K*C)) and ``pi``
    (B, N_a)."""
    b = pi.shape[0]
    mixed = np.broadcast_to(con.mixed.reshape(group.size, -1, group.n_classes, group.card),
                            (group.size, b, group.n_classes, group.card))
    return np.einsum("gbkc,bgk->bgc", mixed, group.class_weights(pi))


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
