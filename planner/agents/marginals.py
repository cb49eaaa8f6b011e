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
is a handful of numpy calls per group; action classes are padded to the group's largest class count.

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

    ``parents`` (G, d); ``table`` (G, P, K*C) for transitions (class-major) or (G, P, K) for rewards, with
    ``P = prod(parent_cards)``; ``classes`` (N_a, G*K) one-hot map from flat actions to (factor, class).
    """

    outputs: np.ndarray
    parents: np.ndarray
    parent_cards: tuple[int, ...]
    card: int
    n_classes: int
    table: np.ndarray
    classes: np.ndarray

    @property
    def size(self) -> int:
        return int(self.outputs.shape[0])

    def class_weights(self, pi: np.ndarray) -> np.ndarray:
        """``w`` (B, G, K) from ``pi`` (B, N_a)."""
        return (pi @ self.classes).reshape(pi.shape[0], self.size, self.n_classes)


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
        if card == 0:
            table = table[..., 0]
        else:
            table = table.reshape(len(members), size, n_classes * card)
        groups.append(_Group(
            outputs=np.array(members, dtype=np.int64),
            parents=np.array([factors[f][0] for f in members], dtype=np.int64).reshape(len(members), -1),
            parent_cards=parent_cards, card=card, n_classes=n_classes, table=table,
            classes=classes.reshape(n_a, len(members) * n_classes)))
    return groups


def _joint_parents(group: _Group, mu: np.ndarray) -> list[np.ndarray]:
    """Prefix outer products of the parent marginals: element j is (G, B, prod(cards[:j])); the last is the joint
    ``J`` (G, B, P). Memory stays about 2P per factor and batch element, whatever the number of parents."""
    mu_t = np.swapaxes(mu, 0, 1)                                                          # (n, B, C)
    prefixes = [np.ones((group.size, mu.shape[0], 1))]
    for j, c in enumerate(group.parent_cards):
        p = mu_t[group.parents[:, j], :, :c]                                               # (G, B, c)
        prefixes.append((prefixes[-1][..., :, None] * p[..., None, :]).reshape(group.size, mu.shape[0], -1))
    return prefixes


def _parent_grads(group: _Group, mu: np.ndarray, prefixes: list[np.ndarray], d_joint: np.ndarray,
                  d_mu: np.ndarray) -> None:
    """Accumulate into ``d_mu`` (B, n, C) the gradient w.r.t. the parent marginals given ``d_joint`` (G, B, P).

    For parent j, dJ/dmu_j contracts ``d_joint`` reshaped (G, B, prefix_j, c_j, suffix_j) with the outer product of
    the parents before j (``prefixes[j]``) and of the parents after j (built right to left)."""
    g, b = d_joint.shape[:2]
    mu_t, d_mu_t = np.swapaxes(mu, 0, 1), np.swapaxes(d_mu, 0, 1)
    suffix = np.ones((g, b, 1))
    for j in range(len(group.parent_cards) - 1, -1, -1):
        c, pre = group.parent_cards[j], prefixes[j].shape[-1]
        left = (prefixes[j][:, :, None, :] @ d_joint.reshape(g, b, pre, -1))[:, :, 0, :]  # (G, B, c*suffix)
        grad = (left.reshape(g, b, c, -1) @ suffix[..., None])[..., 0]                      # (G, B, c)
        np.add.at(d_mu_t[:, :, :c], group.parents[:, j], grad)
        p = mu_t[group.parents[:, j], :, :c]
        suffix = (p[..., :, None] * suffix[..., None, :]).reshape(g, b, -1)


@dataclass
class Tape:
    """What the forward pass keeps for the reverse pass: per step, marginals, action distributions, joints."""

    mus: list[np.ndarray]
    pis: list[np.ndarray]
    trans_prefixes: list[list[list[np.ndarray]]]
    trans_mixed: list[list[np.ndarray]]
    reward_prefixes: list[list[list[np.ndarray]]]
    reward_mixed: list[list[np.ndarray]]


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

    # ------------------------------------------------------------------ helpers
    def point_marginals(self, state: np.ndarray) -> np.ndarray:
        """The delta marginals of a known state: (1, n, C)."""
        mu = np.zeros((1, self.mdp.n_states, self.n_values))
        mu[0, np.arange(self.mdp.n_states), state] = 1.0
        return mu

    def uniform_policy(self) -> np.ndarray:
        """The uniform distribution over the legal flat actions: (1, N_a)."""
        return np.full((1, self.mdp.n_actions), 1.0 / self.mdp.n_actions)

    # ------------------------------------------------------------------ one step
    def expected_reward(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """E[R(s_t, a_t)] under the product of ``mu`` (B|1, n, C) and ``pi`` (B|1, N_a): shape (B,)."""
        total = np.zeros(max(mu.shape[0], pi.shape[0]))
        for group in self.reward_groups:
            joint = _joint_parents(group, mu)[-1]
            mixed = np.swapaxes(joint @ group.table, 0, 1)                                # (B, G, K)
            total = total + (mixed * group.class_weights(pi)).sum(axis=(1, 2))
        return total

    def step(self, mu: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """The next marginals (B, n, C) from ``mu`` (B|1, n, C) and ``pi`` (B|1, N_a)."""
        b = max(mu.shape[0], pi.shape[0])
        nxt = np.zeros((b, self.mdp.n_states, self.n_values))
        for group in self.transition_groups:
            joint = _joint_parents(group, mu)[-1]
            w = group.class_weights(pi)
            if pi.shape[0] == 1:
                table = np.einsum("gpkc,gk->gpc", group.table.reshape(group.size, -1, group.n_classes, group.card),
                                  w[0])
                out = np.swapaxes(joint @ table, 0, 1)                                    # (B, G, C)
            else:
                mixed = (joint @ group.table).reshape(group.size, -1, group.n_classes, group.card)
                out = np.einsum("gbkc,bgk->bgc", np.broadcast_to(mixed, (group.size, b) + mixed.shape[2:]), w)
            nxt[:, group.outputs, :group.card] = out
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
        tape = Tape([np.broadcast_to(mu0, (b,) + mu0.shape[1:])], list(pis), [], [], [], [])
        for t in range(k_steps):
            mu, pi = tape.mus[t], pis[t]
            prefixes = [_joint_parents(g, mu) for g in self.reward_groups]
            tape.reward_prefixes.append(prefixes)
            tape.reward_mixed.append([p[-1] @ g.table for g, p in zip(self.reward_groups, prefixes)])
            if t + 1 == k_steps:
                break
            nxt = np.zeros_like(tape.mus[0])
            t_prefixes, t_mixed = [], []
            for group in self.transition_groups:
                pre = _joint_parents(group, mu)
                mixed = (pre[-1] @ group.table).reshape(group.size, b, group.n_classes, group.card)
                nxt[:, group.outputs, :group.card] = np.einsum("gbkc,bgk->bgc", mixed, group.class_weights(pi))
                t_prefixes.append(pre)
                t_mixed.append(mixed)
            tape.trans_prefixes.append(t_prefixes)
            tape.trans_mixed.append(t_mixed)
            tape.mus.append(nxt)
        return tape

    def _reward_value(self, tape: Tape, t: int) -> np.ndarray:
        pi = tape.pis[t]
        return np.sum([np.einsum("gbk,bgk->b", mixed, g.class_weights(pi))
                       for g, mixed in zip(self.reward_groups, tape.reward_mixed[t])] or [np.zeros(pi.shape[0])],
                      axis=0)

    def _backward(self, tape: Tape) -> np.ndarray:
        k_steps = len(tape.pis)
        grads = np.zeros((k_steps,) + tape.pis[0].shape)
        d_next: np.ndarray | None = None
        for t in range(k_steps - 1, -1, -1):
            mu, pi = tape.mus[t], tape.pis[t]
            b = pi.shape[0]
            d_mu = np.zeros_like(mu) if t > 0 else None
            for group, prefixes, mixed in zip(self.reward_groups, tape.reward_prefixes[t], tape.reward_mixed[t]):
                grads[t] += np.swapaxes(mixed, 0, 1).reshape(b, -1) @ group.classes.T
                if d_mu is not None and group.parent_cards:
                    w = group.class_weights(pi)
                    d_joint = np.swapaxes(w, 0, 1) @ np.swapaxes(group.table, 1, 2)          # (G, B, P)
                    _parent_grads(group, mu, prefixes, d_joint, d_mu)
            if d_next is not None:
                for group, prefixes, mixed in zip(self.transition_groups, tape.trans_prefixes[t],
                                                  tape.trans_mixed[t]):
                    d_out = d_next[:, group.outputs, :group.card]                          # (B, G, C)
                    d_w = np.einsum("gbkc,bgc->bgk", mixed, d_out)
                    grads[t] += d_w.reshape(b, -1) @ group.classes.T
                    if d_mu is not None and group.parent_cards:
                        w = group.class_weights(pi)
                        d_mixed = (w[..., :, None] * d_out[..., None, :]).reshape(b, group.size, -1)
                        d_joint = np.swapaxes(d_mixed, 0, 1) @ np.swapaxes(group.table, 1, 2)  # (G, B, P)
                        _parent_grads(group, mu, prefixes, d_joint, d_mu)
            d_next = d_mu
        return grads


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
