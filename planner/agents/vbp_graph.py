"""The per-MDP layout of the VBP factor graph: factors grouped by shape, flat edge arrays and index arrays.

One time slice ``t`` of a lookahead of ``K`` decisions holds the state variables ``x_t`` (n of them), the flat action
``a_t`` and factors that read parents ``pa`` among the variables of slice t:

* ``transition``: ``P(x_{t+1,i} | pa, class(a_t))`` on slices ``0 .. K-2`` (the state after the last decision is never
  rewarded, so the last transition has no effect on the objective). A reward term with an action axis whose parents
  are contained in a transition's parents is *absorbed* into that transition on these slices: the transition then
  carries ``R(pa, class(a_t))`` too, with the joint action classes of both tables. Absorbing keeps the region
  ``(pa, a_t)`` of the policy whole: the one-variable MDP stays a tree and VBP is exact on it;
* ``action_reward``: a reward term with an action axis, ``R(pa, class(a_t))``; on every slice, or only on the last
  slice when it is absorbed elsewhere. A term without parents is a unary factor on the action;
* ``state_reward``: a reward term without an action axis, ``R(pa)``, on every slice.

``with_final(terms)`` adds *final* reward terms on the last slice only (a leaf value of the steps after the window,
``planner.agents.leaf``): factors of span ``last``, their own regions (never absorbed), numbered after the graph's
own factors, which the new graph shares.

Intermediate variables (``FactoredMDP.intermediates``) are variables ``n .. n + m - 1`` of every slice, beside the
state variables: intermediate ``j`` of slice t has a ``transition`` factor ``P(y_{t,j} | pa, class(a_t))`` of slice t
whose child lies in the *same* slice (``lag`` 0; a next-state transition has lag 1), with the intermediates of slice
t among its parents; the transitions and reward terms of slice t read them like state variables. Such a factor lives on
slices ``0 .. K-2`` (span ``transition``), and on the last slice too (span ``all``) when a reward term reads it,
directly or through other intermediates. Without intermediates the graph is exactly the one of earlier versions.

A factor with a single action class does not connect to the action (``coupled`` is false). A reward term with neither
parents nor classes is a constant (it only enters ``reward_shift``). Rewards are stored shifted by each term's maximum,
``R_r - max R_r`` (so every log potential is <= 0); ``reward_shift`` is the sum of the maxima.

Factors of one kind, span and shape (parent cardinalities, number of classes, child cardinality) form a
``FactorGroup``, processed with one numpy operation per step. Edges are the (factor, parent slot) pairs, numbered group
by group, factor-major then slot: group ``g`` owns edges ``edge_start .. edge_start + G * d``. Messages on edges are
stored padded to ``cmax`` values, the largest cardinality. A parent configuration is flattened to ``p = 0 .. P-1`` in
C order of the parent axes.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse

from planner.mdp import FactoredMDP, Invariant, RewardTerm, Transition

Kind = Literal["transition", "action_reward", "state_reward"]
Span = Literal["transition", "all", "last"]


@dataclass(frozen=True)
class FactorGroup:
    """Factors of one kind, span and shape.

    ``members`` (G,): variable index (transitions) or reward-term index. ``parents`` (G, d). ``table``: transitions
    ``(G, P, C, card)`` probabilities; reward groups ``(G, P, C)`` shifted rewards (``C = 1`` for state rewards).
    ``reward`` (G, P, C): shifted rewards absorbed into transitions (zeros for reward groups, unused).
    ``action_onehot`` (G, N_a, C): flat action -> class of each factor. ``configs`` (G, P): the parent configurations
    each factor keeps (indices into the C-order grid; every configuration, or those the MDP's invariants allow).
    ``cmax``: the graph's largest cardinality, the padded width of every message. ``slot_onehot`` (G, P, d * cmax),
    built on first use (VBP's decision diagrams never build it for their groups of millions of configurations): 1
    where parent slot k takes value v in kept configuration p (column k*cmax + v).
    ``lag``: transitions: the child is variable ``members[g]`` of slice t + lag (1: a next-state variable; 0: an
    intermediate of the same slice).
    """

    kind: Kind
    span: Span
    members: np.ndarray
    parents: np.ndarray
    parent_cards: tuple[int, ...]
    card: int
    n_classes: int
    edge_start: int
    table: np.ndarray
    reward: np.ndarray
    action_onehot: np.ndarray
    configs: np.ndarray
    cmax: int
    lag: int = 1

    @property
    def size(self) -> int:
        return int(self.members.shape[0])

    @functools.cached_property
    def slot_onehot(self) -> np.ndarray:
        """(G, P, d * cmax): 1 where parent slot k takes value v in kept configuration p (column k * cmax + v)."""
        G, P, d = self.size, self.n_configs, self.degree
        digits = _config_digits(self.parent_cards)
        out = np.zeros((G, P, d * self.cmax))
        for g in range(G):
            for k in range(d):
                out[g, np.arange(P), k * self.cmax + digits[k, self.configs[g]]] = 1.0
        return out

    @property
    def degree(self) -> int:
        return len(self.parent_cards)

    @property
    def n_configs(self) -> int:
        """Number of kept parent configurations P."""
        return int(self.configs.shape[1])

    @property
    def coupled(self) -> bool:
        """Whether the factor reads the action (more than one action class)."""
        return self.n_classes > 1

    @property
    def edges(self) -> slice:
        return slice(self.edge_start, self.edge_start + self.size * self.degree)

    def slices(self, lookahead: int) -> tuple[int, int]:
        """``(t0, T)``: the group lives on slices ``t0 .. t0 + T - 1`` of a lookahead of K decisions."""
        if self.span == "transition":
            return 0, lookahead - 1
        if self.span == "last":
            return lookahead - 1, 1
        return 0, lookahead


@dataclass(frozen=True)
class Signatures:
    """The parent configurations of each factor of a group that the factor cannot tell apart: the same transition row
    and absorbed reward in every class (transitions), the same rewards (reward groups). Everything a factor computes
    per configuration except the messages from its parents (its Q, policy and message to the action) is a function
    of the configuration's signature.

    ``label`` (G, P): the signature of each kept configuration, numbered by first appearance (0 .. S_g - 1; so
    ``label`` is ``arange(P)`` when every configuration is its own signature); ``first`` (G, S): the first
    configuration of each signature, S = max S_g, padded with the factor's first configuration; ``count`` (G,): S_g.
    """

    label: np.ndarray
    first: np.ndarray
    count: np.ndarray

    @property
    def size(self) -> int:
        """S, the largest number of signatures of a factor of the group."""
        return int(self.first.shape[1])


def signatures(group: FactorGroup) -> Signatures:
    """The configuration signatures of ``group``: configurations whose rows are equal (by value, so -0.0 and 0.0 are
    one) share one."""
    G, P = group.size, group.n_configs
    rows = group.table.reshape(G, P, -1)
    if group.kind == "transition":
        rows = np.concatenate([rows, group.reward.reshape(G, P, -1)], axis=2)
    labels, firsts = [], []
    for g in range(G):
        _, first, inverse = np.unique(rows[g], axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        labels.append(rank[inverse.reshape(-1)])
        firsts.append(first[order])
    count = np.array([f.size for f in firsts], dtype=np.int64)
    S = int(count.max(initial=1))
    first = np.stack([np.concatenate([f, np.full(S - f.size, f[0])]) for f in firsts]).astype(np.int64)
    return Signatures(np.stack(labels).astype(np.int64).reshape(G, P), first.reshape(G, S), count)


@dataclass(frozen=True)
class _Factor:
    kind: Kind
    span: Span
    member: int
    parents: tuple[int, ...]
    action_class: np.ndarray
    table: np.ndarray       # (P, C, card) or (P, C)
    reward: np.ndarray      # (P, C)
    lag: int = 1            # transitions: the child's slice minus the factor's


def _config_digits(cards: tuple[int, ...]) -> np.ndarray:
    """(d, P) value of each parent slot in each flattened configuration (C order)."""
    if not cards:
        return np.zeros((0, 1), dtype=np.int64)
    return np.indices(cards).reshape(len(cards), -1).astype(np.int64)


def _allowed_configs(parents: tuple[int, ...], pcards: tuple[int, ...],
                     invariants: tuple[Invariant, ...]) -> np.ndarray:
    """Indices of the parent configurations that no invariant excludes: at most one true member of a group among
    the parents; exactly one when the group lies within the parents and is an exactly-one group."""
    digits = _config_digits(pcards)
    ok = np.ones(digits.shape[1], dtype=bool)
    for inv in invariants:
        slots = [k for k, p in enumerate(parents) if p in inv.members]
        if not slots:
            continue
        count = digits[slots].sum(axis=0)
        ok &= count <= 1
        if inv.kind == "exactly_one" and len(slots) == len(inv.members):
            ok &= count == 1
    return np.flatnonzero(ok)


def _shifted(term: RewardTerm) -> np.ndarray:
    """(P, C) the term's table minus its maximum."""
    return (term.table - term.table.max()).reshape(-1, term.n_classes)


def _absorb(index: int, tr: Transition, terms: list[RewardTerm], cards: list[int]) -> _Factor:
    """Transition ``index`` with the reward ``terms`` (parents within the transition's) absorbed, on joint classes."""
    pcards = tuple(cards[p] for p in tr.parents)
    n_configs = int(np.prod(pcards, dtype=np.int64))
    card = cards[index]
    table = tr.table.reshape(n_configs, tr.n_classes, card)
    if not terms:
        return _Factor("transition", "transition", index, tr.parents, tr.action_class, table,
                       np.zeros((n_configs, tr.n_classes)))
    joint = np.stack([tr.action_class] + [t.action_class for t in terms], axis=1)
    combos, action_class = np.unique(joint, axis=0, return_inverse=True)
    grid = _config_digits(pcards)
    reward = np.zeros((n_configs, len(combos)))
    for m, term in enumerate(terms):
        idx = tuple(grid[tr.parents.index(p)] for p in term.parents)
        values = (term.table - term.table.max())[idx]            # (P, C_term)
        reward += values[:, combos[:, m + 1]]
    return _Factor("transition", "transition", index, tr.parents, action_class.reshape(-1),
                   table[:, combos[:, 0], :], reward)


def _host(term: RewardTerm, transitions: tuple[Transition, ...], cards: list[int]) -> int | None:
    """The transition (fewest parent configurations) whose parents contain the term's, or None."""
    best, best_size = None, None
    for i, tr in enumerate(transitions):
        if set(term.parents) <= set(tr.parents):
            size = int(np.prod([cards[p] for p in tr.parents], dtype=np.int64)) * tr.n_classes
            if best_size is None or size < best_size:
                best, best_size = i, size
    return best


class VBPGraph:
    """Shape groups, edges and incidence of one MDP (built once per MDP, shared by every decision).

    Attributes: ``n`` variables per slice (the state variables, then the intermediates), ``n_states`` state variables
    (the observed ones of slice 0), ``cmax`` largest cardinality, ``n_actions``; ``groups``; ``edge_var`` (E,) parent
    variable of every edge; ``incidence`` sparse (n, E) summing edge messages into variables; ``valid`` (n, cmax) bool,
    the values each variable can take; ``reward_shift`` the sum over reward terms of each term's maximum;
    ``reward_scale`` the largest peak-to-peak range of a reward term (1 when every term is constant);
    ``final_shift`` the sum of the maxima of the final terms (``with_final``; 0 without).
    """

    def __init__(self, mdp: FactoredMDP, use_invariants: bool = True) -> None:
        """``use_invariants``: drop the parent configurations that the MDP's invariants exclude (no reachable state
        has them), i.e. constrain every factor's parent pseudo-marginal to the invariants' support."""
        self.n = mdp.n_states + mdp.n_intermediates
        self.n_states = mdp.n_states
        self.n_actions = mdp.n_actions
        self.cardinality = np.asarray(mdp.extended_cardinality, dtype=np.int64)
        self.cmax = int(self.cardinality.max(initial=2))
        self.valid = np.arange(self.cmax)[None, :] < self.cardinality[:, None]
        cards = [int(c) for c in self.cardinality]
        ranges = [float(np.ptp(term.table)) for term in mdp.rewards]
        self.reward_scale = max([r for r in ranges if r > 0], default=1.0)
        self.reward_shift = float(sum(float(term.table.max()) for term in mdp.rewards))

        absorbed: dict[int, list[RewardTerm]] = {}
        factors: list[_Factor] = []
        for r, term in enumerate(mdp.rewards):
            if not term.parents and term.n_classes == 1:
                continue
            empty = np.zeros((1, 1))
            if term.n_classes == 1:
                factors.append(_Factor("state_reward", "all", r, term.parents, term.action_class, _shifted(term),
                                       empty))
                continue
            host = _host(term, mdp.transitions, cards) if term.parents else None
            if host is not None:
                absorbed.setdefault(host, []).append(term)
            factors.append(_Factor("action_reward", "all" if host is None else "last", r, term.parents,
                                   term.action_class, _shifted(term), empty))
        factors += [_absorb(i, tr, absorbed.get(i, []), cards) for i, tr in enumerate(mdp.transitions)]
        read_last = mdp.intermediate_ancestors(tuple(p for term in mdp.rewards for p in term.parents))
        for j, tr in enumerate(mdp.intermediates):
            v = self.n_states + j
            P = int(np.prod([cards[p] for p in tr.parents], dtype=np.int64))
            factors.append(_Factor("transition", "all" if v in read_last else "transition", v, tr.parents,
                                   tr.action_class, tr.table.reshape(P, tr.n_classes, cards[v]),
                                   np.zeros((P, tr.n_classes)), lag=0))

        self.invariants = mdp.invariants if use_invariants else ()
        self.final_shift = 0.0
        self.groups: tuple[FactorGroup, ...] = tuple(self._groups(factors, 0))
        self._index_edges()

    def with_final(self, terms: tuple[RewardTerm, ...]) -> VBPGraph:
        """This graph plus ``terms`` as reward factors of the last slice (span ``last``), after its own factors
        (shared, unchanged; so are their edges); ``final_shift`` is the sum of the terms' maxima."""
        factors = [_Factor("action_reward" if t.n_classes > 1 else "state_reward", "last", r, t.parents,
                           t.action_class, _shifted(t), np.zeros((1, 1)))
                   for r, t in enumerate(terms) if t.parents or t.n_classes > 1]
        graph = copy.copy(self)
        graph.groups = self.groups + tuple(self._groups(factors, self.n_edges))
        graph.final_shift = float(sum(float(t.table.max()) for t in terms))
        graph._index_edges()
        return graph

    def _groups(self, factors: list[_Factor], start: int) -> list[FactorGroup]:
        """``factors`` bucketed into shape groups, their edges numbered from ``start``."""
        cards = [int(c) for c in self.cardinality]
        buckets: dict[tuple, list[tuple[_Factor, np.ndarray]]] = {}
        for f in factors:
            pcards = tuple(cards[p] for p in f.parents)
            kept = _allowed_configs(f.parents, pcards, self.invariants)
            key = (f.kind, f.span, pcards, f.table.shape[1], cards[f.member] if f.kind == "transition" else 0,
                   len(kept), f.lag)
            buckets.setdefault(key, []).append((f, kept))
        order = {"transition": 0, "action_reward": 1, "state_reward": 2}
        groups: list[FactorGroup] = []
        for key in sorted(buckets, key=lambda k: (order[k[0]], k[1:])):
            kind, span, parent_cards, n_classes, card, n_kept, lag = key
            members = [f for f, _ in buckets[key]]
            configs = np.stack([kept for _, kept in buckets[key]])                      # (G, P)
            size, d = len(members), len(parent_cards)
            parents = np.array([f.parents for f in members], dtype=np.int64).reshape(size, d)
            onehot = np.zeros((size, self.n_actions, n_classes))
            for g, f in enumerate(members):
                onehot[g, np.arange(self.n_actions), f.action_class] = 1.0
            table = np.stack([f.table[kept] for f, kept in buckets[key]])
            reward = np.stack([f.reward[kept] if kind == "transition" else f.reward for f, kept in buckets[key]])
            groups.append(FactorGroup(
                kind, span, np.array([f.member for f in members], dtype=np.int64), parents, parent_cards, card,
                n_classes, start, table, reward, onehot, configs, self.cmax, lag))
            start += parents.size
        return groups

    def _index_edges(self) -> None:
        """``n_edges``, ``edge_var`` and ``incidence`` of ``groups``."""
        groups = self.groups
        self.n_edges = sum(int(g.parents.size) for g in groups)
        self.edge_var = (np.concatenate([g.parents.reshape(-1) for g in groups]) if groups
                         else np.zeros(0, dtype=np.int64))
        self.incidence = scipy.sparse.csr_matrix(
            (np.ones(self.n_edges), (self.edge_var, np.arange(self.n_edges))), shape=(self.n, self.n_edges))

    def children(self, lookahead: int) -> np.ndarray:
        """(n, K) number of factors of slice t that read variable j."""
        out = np.zeros((self.n, lookahead))
        for g in self.groups:
            t0, T = g.slices(lookahead)
            if T > 0 and g.degree:
                out[:, t0:t0 + T] += np.bincount(g.parents.reshape(-1), minlength=self.n)[:, None]
        return out

    def coupled_count(self, lookahead: int) -> np.ndarray:
        """(K,) number of factors of slice t connected to the action."""
        out = np.zeros(lookahead)
        for g in self.groups:
            t0, T = g.slices(lookahead)
            if g.coupled:
                out[t0:t0 + T] += g.size
        return out
