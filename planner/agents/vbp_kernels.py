"""VBP message updates (paper, Appendix "Value BP message updates") and the Bethe value, vectorized per factor group.

Notation (log domain, ``tau`` the action temperature: eps for VBP, alpha for MaxEnt). For a factor f of slice t with
parents ``pa`` (configuration p), action classes c and, for transitions, child ``x' = x_{t+1,f}``:

* ``B(x')``: backward message into x' = sum of the messages of the factors of slice t+1 that read x';
* ``logQ(p, c) = log sum_x' P(x'|p,c) exp B(x') + w R(p,c)`` (VBP) or ``E_P[B] + w R`` (MaxEnt, lambda -> 0);
  reward factors have ``logQ = w R``; w is the reward weight (lambda / range for VBP, 1 / range for MaxEnt);
* action cavity ``n(c) = tau LSE_{a in c}(Tot(a) / tau) - mu_f(c)``, with ``Tot(a) = sum_f mu_f(class_f(a))``
  (a running total: each factor subtracts only its own message, no O(N_e^2) cross terms);
* ``log m_b(p) = tau LSE_c((logQ + n) / tau)``, the policy ``log q(c|p) = (logQ + n - log m_b) / tau``;
* ``M(p) = sum_k lambda_k(p_k)``, the messages from the parents; VBP: ``lambda_k = F_k + (sum of the messages of
  the other factors reading k)`` (cavity); MaxEnt: the forward marginal ``log softmax F_k`` (the posterior dynamics
  equal the prior dynamics as lambda -> 0, so the states are not reweighted by values);
* ``A(p) = M(p) + log m_b(p)`` (VBP) or ``M(p)`` (MaxEnt): the log pseudo-marginal of the parents, up to a constant;
* to parent k: ``nu_k(v) = LSE_{p: p_k = v}(A(p) - lambda_k(v))`` (VBP) or ``E[log m_b | p_k = v]`` (MaxEnt);
* to the action: ``mu(c) = tau LSE_p(A(p) + (logQ(p,c) - log m_b(p)) / tau)``;
* to the child: ``F(x') = log sum_{p,c} exp(A + log q(c|p)) P(x'|p,c) / Q(p,c)`` (VBP, a cavity) or without the
  ``/ Q`` (MaxEnt, a rollout of the soft policy).

All messages are updated in parallel (flooding, Jacobi in time and across factors) and damped in log space; the
fixed points are those of the sequential schedule. The value is the smoothed Bethe objective (1/w)(-E + H) evaluated
at the current pseudo-marginals (``free_energy``), exact on trees such as a one-variable MDP.

Signatures. ``logQ``, ``n``, ``log q(c|p)`` and ``log m_b`` depend on a configuration p only through its signature
s(p) (``vbp_graph.signatures``: the configurations with the same transition rows and absorbed rewards in every
class), and ``A(p) = M(p) + log m_b(s(p))``. So the kernel computes them on the S signatures of each factor, never on
the (C, P) grid: the configurations enter through ``M`` and ``A`` (G, T, P) and through their log-sums per signature
``logSA(s) = LSE_{p: s(p) = s} A(p)``, and the messages to the action and the child are sums over (s, c):
``mu(c) = tau LSE_s(logSA(s) + log q(c|s)) - n(c)``, ``F(x') = log sum_{s,c} exp(logSA + log q - log Q) P(x'|s, c)``.
On the IPPC domains S is small (crossing_traffic_10: 2,048 configurations, 32 signatures); a group with more than
``MAX_SIGNATURES`` keeps one signature per configuration. Everything is float64.

Decision diagrams. A group whose configuration sums cost more than DIAGRAM_MIN_WORK (push_your_luck's reward over
20 booleans: 2^20 configurations) computes ``logSA`` and the messages to its parents on a diagram of its signatures
(``planner.agents.vbp_diagram``, ``_Layout.diagram``) and never forms a (G, T, P) array; its H(p) in the value comes
from the parents' and signatures' marginals. VBP mode only (MaxEnt keeps the sums below).

No exponential over the configurations: the parent messages are max-normalized and floored (``lambda`` in
[PARENT_FLOOR, 0]), so the parent weights ``exp(M(p)) = prod_k exp(lambda_k(p_k))`` lie in [e^(d PARENT_FLOOR), 1]
and, when every configuration is kept, are an outer product of d small vectors (as ``M`` is an outer sum).
``logSA(s) = log m_b(s) + log sum_{p in s} exp(M(p))``, and the message to the parents sums ``exp(A(p) - top) =
exp(M(p)) exp(log m_b(s(p)) - top)`` with ``top = max_s logSA(s)`` (between max A and max A + log P). With more
than SAFE_RANGE / -PARENT_FLOOR = 14 parents the weights may leave the normal float64 range: the group then checks
that every signature's sum is at least exp(-CHECK_RANGE) and otherwise recomputes the update from ``M`` with a
maximum per signature.

Arrays: ``nu`` (E, K, cmax) factor-to-parent messages; ``mu[g]`` (G, T, C) factor-to-action messages of coupled
groups; ``F`` (n, K, cmax) forward messages into the variables of each slice (slice 0 is the observed state; n counts
the intermediates, whose factors send theirs within the slice: ``FactorGroup.lag``). The
per-group temporaries of size (G, T, P) live in work arrays that the kernel keeps across updates and decisions
(``VBPKernel._work``): allocating them afresh costs page faults on every update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.agents import vbp_diagram
from planner.agents.vbp_diagram import Diagram
from planner.agents.vbp_graph import FactorGroup, VBPGraph, signatures

FLOOR = -1e3   # log of "impossible": exp(FLOOR) is 0 in float64
TINY = 1e-300  # added before a log of a sum of exponentials that may underflow
PARENT_FLOOR = -50.0  # messages from parents below this (relative weight e^-50) are raised to it
SAFE_RANGE = 700.0  # exp(-SAFE_RANGE) is a normal float64 (> 2.2e-308): sums of such weights keep full precision
CHECK_RANGE = 350.0  # parent weights that may leave the normal range: exact again unless a signature's sum is below
MAX_SIGNATURES = 64  # a group whose factors have more signatures keeps one per configuration
DIAGRAM_MIN_WORK = 1 << 21  # VBP on a group whose configuration sums G * P * d * cmax exceed this (every
# configuration kept) sums on a decision diagram (``planner.agents.vbp_diagram``) instead: the largest group of the
# IPPC 2011 instances (elevators 10's two factors of 15 parents) has 1,966,080, so they keep the sums below
DIAGRAM_EDGES_PER_CONFIG = 1.0  # ... when the diagram has fewer edges than this many per factor and configuration
# ... and so does a group with more than half as many signatures as configurations (little to save, and the
# signature sums and look-ups cost more numpy calls)


@dataclass
class Messages:
    """The state of one VBP run over a lookahead of K decisions (see the module docstring for shapes)."""

    nu: np.ndarray
    mu: list[np.ndarray | None]
    F: np.ndarray
    B: np.ndarray | None = None
    iterations: int = 0
    delta: float = np.inf
    extra: dict[str, float] = field(default_factory=dict)
    changes: list[float] = field(default_factory=list)   # the change of every iteration so far, in order

    @property
    def lookahead(self) -> int:
        return int(self.F.shape[1])

    def copy(self) -> Messages:
        return Messages(self.nu.copy(), [None if m is None else m.copy() for m in self.mu], self.F.copy(),
                        None if self.B is None else self.B.copy(), self.iterations, self.delta, dict(self.extra),
                        list(self.changes))


@dataclass
class _Local:
    """Per-group quantities of one update on its signatures (S) and configurations (P)."""

    lam: np.ndarray                 # (G, T, d * cmax) messages from the parents (floored at PARENT_FLOOR)
    logQ: np.ndarray                # (G, T, C, S)
    logQ_trans: np.ndarray | None   # (G, T, C, S) the transition part of logQ (without absorbed rewards)
    logmb: np.ndarray               # (G, T, S) log m_b of each signature
    logqc: np.ndarray               # (G, T, C, S) log q(c | s)
    logSA: np.ndarray               # (G, T, S) LSE of A over each signature's configurations (-inf: padding)
    cavity: np.ndarray              # (G, T, C) the action's message to the factor, per class
    B: np.ndarray | None            # (G, T, card) backward messages into the children (transitions)
    M: np.ndarray | None            # (G, T, P) M, when computed (one signature per configuration, or exactly)
    EM: np.ndarray | None           # (G, T, P) exp(M), in the normal range (signatures' sums, no M)
    alpha: list[tuple[np.ndarray, np.ndarray]] | None = None  # a diagram's forward pass (no (G, T, P) array)


@dataclass(frozen=True)
class _Span:
    """The slices ``t0 .. t0 + T - 1`` of one group that an update covers; ``offset`` is t0 minus the group's first
    slice (the index of t0 in the group's action messages)."""

    t0: int
    T: int
    offset: int


def _span(grp: FactorGroup, lookahead: int, window: tuple[int, int] | None) -> _Span | None:
    """The group's slices within ``window`` = (lo, hi) (all of them when None); None when there are none."""
    t0, T = grp.slices(lookahead)
    lo, hi = (t0, t0 + T) if window is None else (max(t0, window[0]), min(t0 + T, window[1]))
    return _Span(lo, hi - lo, lo - t0) if hi > lo else None


@dataclass
class _Proposal:
    """The updated messages of one group on ``span``: to the parents (G*d, T, cmax), to the children (G, T, card),
    to the action (G, T, C); None where the group has none (or they were not asked for)."""

    group: int
    span: _Span
    nu: np.ndarray | None
    F: np.ndarray | None
    mu: np.ndarray | None


def _prob_change(new: np.ndarray, old: np.ndarray, tau: float) -> float:
    """Largest absolute change between ``softmax(new / tau)`` and ``softmax(old / tau)`` along the last axis."""
    if not new.size:
        return 0.0
    p = np.exp((new - new.max(axis=-1, keepdims=True)) / tau)
    q = np.exp((old - old.max(axis=-1, keepdims=True)) / tau)
    return float(np.abs(p / p.sum(axis=-1, keepdims=True) - q / q.sum(axis=-1, keepdims=True)).max())


def _apply(x: np.ndarray, matrix: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``x`` (G, T, m) times a shared (m, k) matrix (one 2-D product) or a per-factor (G, m, k) one -> (G, T, k),
    into ``out`` (G, T, k) when given."""
    if matrix.ndim == 2:
        G, T, m = x.shape
        flat = None if out is None else out.reshape(G * T, -1)
        return np.matmul(x.reshape(G * T, m), matrix, out=flat).reshape(G, T, -1)
    return np.matmul(x, matrix, out=out)


def _lse(x: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(np.log(np.exp(x - m).sum(axis=axis, keepdims=True)) + m, axis=axis)


@dataclass(frozen=True)
class _Layout:
    """Arrays of one group on its S signatures (padded to the group's largest S_g) arranged for matrix products.

    ``rows_in`` (G, card, C*S) and ``rows_out`` (G, C*S, card): P(x' | s, c) (None for reward groups); ``potential``
    (G, C, S) weighted shifted rewards (``has_potential``: not all 0); ``present`` (G, 1, S) false on padding;
    ``scatter`` (P, S) or (G, P, S), one-hot configuration -> signature (``x @ scatter`` sums configurations per
    signature), None when the signatures are the configurations (S = P); ``label`` (P,), or (G, P) offset by g * S,
    the signature of each configuration; ``grid``: every factor keeps every configuration (C order), so that ``M``
    and ``exp(M)`` are outer sums and products of the parent messages; ``checked``: the parent weights exp(M) >=
    exp(d * PARENT_FLOOR) may leave the normal range (d * -PARENT_FLOOR > SAFE_RANGE), so the signatures' sums are
    checked and recomputed exactly, each shifted by its signature's maximum (found on ``order`` (G, P), each
    factor's configurations sorted by signature, cut at ``starts``, G arrays of S_g), when one is below
    exp(-CHECK_RANGE); ``class_map`` (N_a, G*C) flat action -> (factor, class); ``config_map`` (G, P, d*cmax), or
    (P, d*cmax) when every factor keeps the same configurations, configuration -> (slot, value), and its transpose
    ``config_map_t``. ``diagram``: the group's signatures as a decision diagram (VBP mode, configuration sums above
    DIAGRAM_MIN_WORK, every configuration kept, fewer edges than configurations); the kernel then sums on it, the
    signatures are never merged into configurations (no MAX_SIGNATURES), and ``scatter``, ``config_map`` and
    ``config_map_t`` are None."""

    rows_in: np.ndarray | None
    rows_out: np.ndarray | None
    potential: np.ndarray
    has_potential: bool
    present: np.ndarray
    scatter: np.ndarray | None
    label: np.ndarray
    grid: bool
    checked: bool
    order: np.ndarray
    starts: tuple[np.ndarray, ...]
    class_map: np.ndarray
    config_map: np.ndarray | None
    config_map_t: np.ndarray | None
    diagram: Diagram | None = None

    @property
    def n_signatures(self) -> int:
        return int(self.present.shape[-1])


def _shared(per_factor: np.ndarray) -> np.ndarray:
    """``per_factor`` (G, ...) as one (...) array when every factor has the same (one 2-D product instead of G)."""
    return np.ascontiguousarray(per_factor[0] if np.all(per_factor == per_factor[:1]) else per_factor)


def _layout(grp: FactorGroup, weight: float, maxent: bool) -> _Layout:
    G, P, C, cmax = grp.size, grp.n_configs, grp.n_classes, grp.cmax
    sig = signatures(grp)
    label, first, count = sig.label, sig.first, sig.count
    grid = P == math.prod(grp.parent_cards) and bool(np.all(grp.configs == np.arange(P)))
    diagram = None
    if not maxent and grid and grp.degree and G * P * grp.degree * cmax > DIAGRAM_MIN_WORK:
        diagram = Diagram.smallest(label, grp.parent_cards, sig.size)
        if diagram.n_edges >= DIAGRAM_EDGES_PER_CONFIG * G * P:
            diagram = None
    if diagram is None and (sig.size > MAX_SIGNATURES or 2 * sig.size > P):   # one signature per configuration
        label = first = np.broadcast_to(np.arange(P), (G, P))
        count = np.full(G, P)
    S = int(first.shape[1])
    by_factor = np.arange(G)[:, None]
    rows_in = rows_out = None
    if grp.kind == "transition":
        rows = grp.table[by_factor, first]                             # (G, S, C, card)
        rows_in = np.ascontiguousarray(rows.transpose(0, 3, 2, 1).reshape(G, grp.card, C * S))
        rows_out = np.ascontiguousarray(rows.transpose(0, 2, 1, 3).reshape(G, C * S, grp.card))
        potential = weight * grp.reward[by_factor, first].transpose(0, 2, 1)
    else:
        potential = weight * grp.table[by_factor, first].transpose(0, 2, 1)
    class_map = np.ascontiguousarray(grp.action_onehot.transpose(1, 0, 2).reshape(-1, G * C))
    present = (np.arange(S)[None, :] < count[:, None])[:, None, :]
    if diagram is not None:
        return _Layout(rows_in, rows_out, np.ascontiguousarray(potential), bool(np.any(potential != 0)), present,
                       None, _flat_labels(label, S), grid, False, np.zeros((G, 0), dtype=np.int64), (), class_map,
                       None, None, diagram)
    scatter = None
    if S < P or np.any(label != np.arange(P)):
        onehot = np.zeros((G, P, S))
        onehot[by_factor, np.arange(P)[None, :], label] = 1.0
        scatter = _shared(onehot)
    order = np.argsort(label, axis=1, kind="stable")
    starts = tuple(np.flatnonzero(np.r_[True, np.diff(np.sort(row)) != 0]) for row in label)
    config_map = _shared(grp.slot_onehot)
    return _Layout(rows_in, rows_out, np.ascontiguousarray(potential), bool(np.any(potential != 0)), present,
                   scatter, _flat_labels(label, S), grid, grp.degree * -PARENT_FLOOR > SAFE_RANGE, order, starts,
                   class_map, config_map, np.ascontiguousarray(np.swapaxes(config_map, -1, -2)))


def _flat_labels(label: np.ndarray, S: int) -> np.ndarray:
    """The signature of each configuration, (P,) when every factor has the same, else (G, P) offset by g * S."""
    shared = _shared(np.asarray(label))
    return shared if shared.ndim == 1 else np.ascontiguousarray(shared + S * np.arange(shared.shape[0])[:, None])


def _outer(factors: list[np.ndarray], op: np.ufunc, out: np.ndarray) -> np.ndarray:
    """``op`` (add or multiply) of one value of each of the d ``factors`` (N, c_k), for every configuration in C
    order, into ``out`` (N, prod c_k). Built from the last parent on, so that the long axis is the inner loop."""
    if len(factors) == 1:
        np.copyto(out, factors[0])
        return out
    acc = factors[-1]
    for f in factors[-2:0:-1]:
        acc = op(f[:, :, None], acc[:, None, :]).reshape(acc.shape[0], -1)
    first = factors[0]
    op(first[:, :, None], acc[:, None, :], out=out.reshape(acc.shape[0], first.shape[1], acc.shape[1]))
    return out


def _take(values: np.ndarray, label: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``values`` (G, T, S) of each configuration's signature (``label`` (P,), or (G, P) offset by g * S: the
    signatures of each factor in the (G*S) flattening) into ``out`` (G, T, P)."""
    if label.ndim == 1:
        return np.take(values, label, axis=-1, out=out)
    G, T, S = values.shape
    picked = np.take(values.transpose(1, 0, 2).reshape(T, G * S), label.reshape(-1), axis=1)      # (T, G*P)
    np.copyto(out, picked.reshape(T, G, -1).transpose(1, 0, 2))
    return out


class VBPKernel:
    """Message updates and values for one MDP graph in one mode (``maxent`` False: VBP; True: MaxEnt, lambda -> 0).

    ``weight`` multiplies the shifted rewards into log potentials (VBP: lambda / range; MaxEnt: 1 / range).
    ``base``: a kernel (same weight and mode) of the graph that ``graph`` extends (``VBPGraph.with_final``), whose
    layouts of the shared groups and whose work arrays this kernel reuses (so only one of them may run at a time).
    """

    def __init__(self, graph: VBPGraph, weight: float, maxent: bool, base: VBPKernel | None = None) -> None:
        self.graph = graph
        self.weight = float(weight)
        self.maxent = bool(maxent)
        shared: list[_Layout] = []
        self._scratch: dict[tuple[int, str, type], np.ndarray] = {}
        self._views: dict[tuple[int, str, type, tuple[int, ...]], np.ndarray] = {}
        if base is not None:
            own = base.graph.groups
            extends = len(graph.groups) >= len(own) and all(a is b for a, b in zip(graph.groups, own, strict=False))
            if (base.weight, base.maxent) != (self.weight, self.maxent) or not extends:
                raise ValueError("base must be a kernel of the same weight and mode whose graph this one extends")
            shared, self._scratch, self._views = base._layouts, base._scratch, base._views
        self._layouts: list[_Layout] = shared + [_layout(g, self.weight, self.maxent)
                                                 for g in graph.groups[len(shared):]]

    def _work(self, gi: int, name: str, shape: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
        """A reusable work array ``name`` of group ``gi``: the large temporaries of an update would otherwise be
        fresh pages (page faults) on every iteration. Valid until the next request of the same name and group."""
        view = self._views.get((gi, name, dtype, shape))
        if view is None:
            size = math.prod(shape)
            flat = self._scratch.get((gi, name, dtype))
            if flat is None or flat.size < size:
                flat = self._scratch[gi, name, dtype] = np.empty(size, dtype=dtype)
                for key in [key for key in self._views if key[:3] == (gi, name, dtype)]:
                    del self._views[key]                    # in place: a kernel with the same base shares them
            view = self._views[gi, name, dtype, shape] = flat[:size].reshape(shape)
        return view

    # ---------------------------------------------------------------------------------------------- set-up
    def initial(self, state: np.ndarray, lookahead: int, sweep: bool = False) -> Messages:
        """Zero (uniform) messages for a lookahead of K decisions with slice 0 clamped to ``state`` (n,); ``sweep``
        adds the sweep schedule's backward slice messages ``B`` (uniform)."""
        g = self.graph
        F = np.where(g.valid[:, None, :], 0.0, FLOOR).repeat(lookahead, axis=1)
        nu = np.zeros((g.n_edges, lookahead, g.cmax))
        mu = [np.zeros((grp.size, grp.slices(lookahead)[1], grp.n_classes)) if grp.coupled else None
              for grp in g.groups]
        msg = Messages(nu, mu, F, F.copy() if sweep else None)
        self.clamp(msg, state)
        return msg

    def clamp(self, msg: Messages, state: np.ndarray) -> None:
        """Set the slice-0 forward messages of the state variables to the observed ``state`` (n_states,) (those of
        the intermediates come from their factors)."""
        n = self.graph.n_states
        msg.F[:n, 0, :] = FLOOR
        msg.F[np.arange(n), 0, state] = 0.0

    def shifted(self, previous: Messages, state: np.ndarray, lookahead: int) -> Messages:
        """Warm start: the previous decision's messages moved one slice earlier (slice t <- t + 1), re-clamped."""
        fresh = self.initial(state, lookahead, sweep=previous.B is not None)
        keep = min(lookahead, previous.lookahead - 1)
        if keep <= 0:
            return fresh
        fresh.F[:, 1:keep] = previous.F[:, 2:keep + 1]
        fresh.F[self.graph.n_states:, 0] = previous.F[self.graph.n_states:, 1]       # intermediates of slice 0
        if fresh.B is not None and previous.B is not None:
            fresh.B[:, :keep] = previous.B[:, 1:keep + 1]
        fresh.nu[:, :keep] = previous.nu[:, 1:keep + 1]
        for gi, grp in enumerate(self.graph.groups):
            t0, T = grp.slices(lookahead)
            old_T = grp.slices(previous.lookahead)[1]
            outside = np.ones(lookahead, dtype=bool)
            outside[t0:t0 + T] = False
            fresh.nu[grp.edges, outside] = 0.0          # no factor there: its messages stay uniform
            if grp.coupled and T > 0 and grp.span != "last":
                n = min(T, old_T - 1)
                if n > 0:
                    new_mu, old_mu = fresh.mu[gi], previous.mu[gi]
                    assert new_mu is not None and old_mu is not None  # coupled groups carry action messages
                    new_mu[:, :n] = old_mu[:, 1:n + 1]
        return fresh

    # ---------------------------------------------------------------------------------------------- pieces
    def _totals(self, nu: np.ndarray) -> np.ndarray:
        """(n, K, cmax) sum over the factors of each slice of their messages to each variable."""
        E, K, C = nu.shape
        return np.asarray(self.graph.incidence @ nu.reshape(E, K * C)).reshape(self.graph.n, K, C)

    def _parent_messages(self, msg: Messages, tot: np.ndarray) -> np.ndarray:
        """(E, K, cmax) lambda: messages from the variables to the factors reading them, floored at PARENT_FLOOR."""
        g = self.graph
        if self.maxent:
            F = msg.F - _lse(msg.F, -1)[..., None]
            return np.maximum(F[g.edge_var], PARENT_FLOOR)
        lam = (msg.F + tot)[g.edge_var] - msg.nu
        lam -= lam.max(axis=-1, keepdims=True)
        return np.maximum(lam, PARENT_FLOOR, out=lam)

    def _action_totals(self, mu: list[np.ndarray | None], lookahead: int) -> np.ndarray:
        """(K, N_a) Tot(a): the sum of every coupled factor's message to the action of its slice."""
        tot = np.zeros((lookahead, self.graph.n_actions))
        for grp, lay, m in zip(self.graph.groups, self._layouts, mu, strict=True):
            if m is not None and m.shape[1] > 0:
                t0, T = grp.slices(lookahead)
                tot[t0:t0 + T] += m.transpose(1, 0, 2).reshape(T, -1) @ lay.class_map.T
        return tot

    def _class_lse(self, gi: int, action_tot: np.ndarray, tau: float) -> np.ndarray:
        """(G, T, C) tau LSE over the flat actions of each class of ``action_tot`` (T, N_a)."""
        grp = self.graph.groups[gi]
        top = action_tot.max(axis=-1, keepdims=True)
        sums = np.exp((action_tot - top) / tau) @ self._layouts[gi].class_map          # (T, G*C)
        out = tau * np.log(sums + TINY) + top
        return out.reshape(-1, grp.size, grp.n_classes).transpose(1, 0, 2)

    def _local(self, gi: int, msg: Messages, lam: np.ndarray, tot: np.ndarray, action_tot: np.ndarray,
               tau: float, span: _Span) -> _Local:
        """The group's quantities on the slices of ``span``. The (G, T, P) arrays are the group's work arrays
        (``_work``): valid until the next update of the group. Transitions read their children's backward messages
        from ``msg.B`` when it is set (the sweep schedule's damped slice messages), else from ``tot``."""
        grp, lay = self.graph.groups[gi], self._layouts[gi]
        K = msg.lookahead
        t0, T = span.t0, span.T
        G, d, C, S = grp.size, grp.degree, grp.n_classes, lay.n_signatures
        cmax = self.graph.cmax
        lam_g = lam[grp.edges].reshape(G, d, K, cmax)[:, :, t0:t0 + T].transpose(0, 2, 1, 3).reshape(G, T, d * cmax)
        B = logQ_trans = None
        if grp.kind == "transition":
            assert lay.rows_in is not None  # transition groups have their rows
            source = tot if msg.B is None else msg.B
            B = source[grp.members, t0 + grp.lag:t0 + T + grp.lag, :grp.card]                   # (G, T, card)
            if self.maxent:
                logQ_trans = np.matmul(B, lay.rows_in)
            else:
                top = B.max(axis=-1, keepdims=True)
                logQ_trans = np.matmul(np.exp(B - top), lay.rows_in)
                np.log(np.maximum(logQ_trans, TINY, out=logQ_trans), out=logQ_trans)
                logQ_trans += top
            logQ_trans = logQ_trans.reshape(G, T, C, S)
            logQ = logQ_trans + lay.potential[:, None] if lay.has_potential else logQ_trans
        else:
            logQ = np.broadcast_to(lay.potential[:, None], (G, T, C, S))
        if grp.coupled:
            mu = msg.mu[gi]
            assert mu is not None  # coupled groups carry action messages
            cavity = self._class_lse(gi, action_tot[t0:t0 + T], tau) - mu[:, span.offset:span.offset + T]
            Z = (logQ + cavity[..., None]) / tau                                           # (G, T, C, S)
            lse = _lse(Z, 2)
            logqc = Z - lse[:, :, None, :]                                                 # log q(c | s)
            logmb_s = tau * lse
        else:
            cavity = np.zeros((G, T, C))
            logqc = np.zeros((G, T, C, S))
            logmb_s = logQ[:, :, 0, :]
        M = EM = alpha = None
        if lay.diagram is not None:
            alpha = lay.diagram.forward(self._slot_messages(gi, lam_g), np.repeat(lay.diagram.roots, T))
            ends = Diagram.log(alpha[-1]).reshape(G, T, G, S)[np.arange(G), :, np.arange(G), :]      # (G, T, S)
            logSM = np.where(lay.present, ends, -np.inf)
        elif lay.scatter is None:                                           # one configuration per signature
            logSM = M = self._parent_sum(gi, lam_g)
        else:
            EM = self._parent_weights(gi, lam_g)
            sums = _apply(EM, lay.scatter)                                                 # (G, T, S)
            present = np.broadcast_to(lay.present, sums.shape)
            if lay.checked and float(sums.min(where=present, initial=np.inf)) < math.exp(-CHECK_RANGE):
                EM, M = None, self._parent_sum(gi, lam_g)
                logSM = self._segment_lse(gi, M)
            else:
                logSM = np.full_like(sums, -np.inf)
                np.log(sums, out=logSM, where=present)
        logSA = logSM if self.maxent else logSM + logmb_s
        return _Local(lam_g, logQ, logQ_trans, logmb_s, logqc, logSA, cavity, B, M, EM, alpha)

    def _slot_messages(self, gi: int, lam_g: np.ndarray) -> list[np.ndarray]:
        """The messages from each parent slot j, (G*T, c_j), of ``lam_g`` (G, T, d*cmax)."""
        grp = self.graph.groups[gi]
        per_slot = lam_g.reshape(-1, grp.degree, self.graph.cmax)
        return [per_slot[:, k, :c] for k, c in enumerate(grp.parent_cards)]

    def _diagram_to_parents(self, gi: int, loc: _Local) -> np.ndarray:
        """(G, T, d, cmax) on a diagram group (VBP): ``log sum_{p: p_k = v} exp(A(p) - lambda_k(v))`` for parent slot
        k and value v, -inf on the padding values."""
        grp, lay = self.graph.groups[gi], self._layouts[gi]
        assert lay.diagram is not None and loc.alpha is not None  # a diagram group's forward pass
        G, T, S = loc.logmb.shape
        beta = np.full((G, T, G, S), -np.inf)
        beta[np.arange(G), :, np.arange(G), :] = np.where(lay.present, loc.logmb, -np.inf)
        beta = np.maximum(beta.reshape(G * T, G * S), vbp_diagram.NEG)
        sums = lay.diagram.to_parents(loc.alpha, self._slot_messages(gi, loc.lam), beta)
        out = np.full((G * T, grp.degree, self.graph.cmax), -np.inf)
        for k, c in enumerate(grp.parent_cards):
            out[:, k, :c] = sums[k]
        return out.reshape(G, T, grp.degree, -1)

    def _parent_sum(self, gi: int, lam_g: np.ndarray) -> np.ndarray:
        """(G, T, P) M, the sum of the messages from the parents (``lam_g`` (G, T, d*cmax)) of each configuration."""
        grp, lay = self.graph.groups[gi], self._layouts[gi]
        G, T = lam_g.shape[:2]
        out = self._work(gi, "M", (G, T, grp.n_configs))
        if not grp.degree:
            out[...] = 0.0
        elif lay.grid:
            per_slot = lam_g.reshape(G * T, grp.degree, -1)
            _outer([per_slot[:, k, :c] for k, c in enumerate(grp.parent_cards)], np.add, out.reshape(G * T, -1))
        else:
            assert lay.config_map_t is not None  # diagram groups keep every configuration (grids)
            _apply(lam_g, lay.config_map_t, out)
        return out

    def _parent_weights(self, gi: int, lam_g: np.ndarray) -> np.ndarray:
        """(G, T, P) exp(M) of each configuration: products of the parents' exp(lambda), each in [e^PARENT_FLOOR, 1],
        so no shift (M <= 0, and the largest M is 0 when every configuration is kept)."""
        grp, lay = self.graph.groups[gi], self._layouts[gi]
        G, T = lam_g.shape[:2]
        out = self._work(gi, "EM", (G, T, grp.n_configs))
        if not grp.degree:
            out[...] = 1.0
        elif lay.grid:
            per_slot = np.exp(lam_g).reshape(G * T, grp.degree, -1)
            _outer([per_slot[:, k, :c] for k, c in enumerate(grp.parent_cards)], np.multiply,
                   out.reshape(G * T, -1))
        else:
            assert lay.config_map_t is not None  # diagram groups keep every configuration (grids)
            np.exp(_apply(lam_g, lay.config_map_t, out), out=out)
        return out

    def _segment_lse(self, gi: int, M: np.ndarray) -> np.ndarray:
        """(G, T, S) LSE of ``M`` (G, T, P) over the configurations of each signature, each shifted by its
        signature's maximum; -inf on padding."""
        lay = self._layouts[gi]
        assert lay.scatter is not None  # signatures that group configurations
        G, T, P = M.shape
        top = np.zeros((G, T, lay.n_signatures))
        for g, (order, starts) in enumerate(zip(lay.order, lay.starts, strict=True)):
            top[g, :, :starts.size] = np.maximum.reduceat(M[g][:, order], starts, axis=-1)
        weights = np.subtract(M, _take(top, lay.label, self._work(gi, "shift", (G, T, P))),
                              out=self._work(gi, "W", (G, T, P)))
        sums = _apply(np.exp(weights, out=weights), lay.scatter)
        out = np.full_like(sums, -np.inf)
        np.log(sums, out=out, where=np.broadcast_to(lay.present, sums.shape))
        return out + top

    def _config_logmb(self, gi: int, loc: _Local) -> np.ndarray:
        """(G, T, P) log m_b of each configuration."""
        lay = self._layouts[gi]
        if lay.scatter is None:
            return loc.logmb
        G, T = loc.logmb.shape[:2]
        return _take(loc.logmb, lay.label, self._work(gi, "logmb", (G, T, self.graph.groups[gi].n_configs)))

    def _config_log_marginal(self, gi: int, loc: _Local) -> np.ndarray:
        """(G, T, P) A = M + log m_b (VBP) or M (MaxEnt) of each configuration."""
        M = loc.M if loc.M is not None else self._parent_sum(gi, loc.lam)
        return M if self.maxent else M + self._config_logmb(gi, loc)

    def _to_parents(self, gi: int, loc: _Local) -> np.ndarray:
        """(G, d, T, cmax) proposals of the messages to the parents, max-normalized.

        VBP: the LSE over the configurations with p_k = v of A, minus lambda_k(v) (the own message, exactly as it
        entered A). MaxEnt: E[log m_b | p_k = v] under the product of the forward marginals.
        """
        grp, lay = self.graph.groups[gi], self._layouts[gi]
        G, T = loc.lam.shape[:2]
        P, d = grp.n_configs, grp.degree
        if lay.diagram is not None:
            # as below, with sums = exp(lambda + the diagram's sum - top) (G, T, d, cmax) and top = max_s logSA
            top = loc.logSA.max(axis=-1, keepdims=True)[..., None]
            lam = loc.lam.reshape(G, T, d, -1)
            out = np.logaddexp(lam + self._diagram_to_parents(gi, loc) - top, math.log(TINY)) + top - lam
            out = out.transpose(0, 2, 1, 3)
            return out - out.max(axis=-1, keepdims=True)
        weights = self._work(gi, "E", (G, T, P))
        if self.maxent:
            # weights exp(M) log m_b
            if loc.EM is None:
                assert loc.M is not None  # computed when EM is not
                np.exp(loc.M, out=weights)
            else:
                np.copyto(weights, loc.EM)
            assert lay.config_map is not None  # no diagram in MaxEnt mode
            sums = _apply(np.multiply(weights, self._config_logmb(gi, loc), out=weights), lay.config_map)
            out = sums * np.exp(-loc.lam)
        else:
            # weights exp(A - top): top = max A from M, or top = max_s logSA (in [max A, max A + log P]) from the
            # normal-range exp(M) times exp(log m_b - top) per signature
            if loc.EM is None:
                A = self._config_log_marginal(gi, loc)
                top = A.max(axis=-1, keepdims=True)
                np.exp(np.subtract(A, top, out=weights), out=weights)
            else:
                top = loc.logSA.max(axis=-1, keepdims=True)
                np.multiply(loc.EM, _take(np.exp(loc.logmb - top), lay.label, weights), out=weights)
            assert lay.config_map is not None  # diagram groups returned above
            sums = _apply(weights, lay.config_map)                                              # (G, T, d*cmax)
            out = np.log(sums + TINY) + top - loc.lam
        out = out.reshape(G, T, d, self.graph.cmax).transpose(0, 2, 1, 3)
        return out - out.max(axis=-1, keepdims=True)

    @staticmethod
    def _to_action(loc: _Local, tau: float) -> np.ndarray:
        """(G, T, C) proposals of the messages to the action, max-normalized.

        ``tau LSE_p(A + (logQ - log m_b) / tau) = tau LSE_p(A + log q(c|p)) - n(c)``, summed per signature.
        """
        mu = tau * _lse(loc.logSA[:, :, None, :] + loc.logqc, -1) - loc.cavity
        return mu - mu.max(axis=-1, keepdims=True)

    def _to_child(self, gi: int, loc: _Local, normalized: bool) -> np.ndarray:
        """(G, T, card) log of the message to the child; ``normalized``: the pseudo-marginal q(p, c) sums to 1 (the
        value's read-out)."""
        lay = self._layouts[gi]
        assert loc.logQ_trans is not None and lay.rows_out is not None  # a transition group
        L = loc.logSA[:, :, None, :] + loc.logqc                            # log q(s, c), up to a constant
        if not self.maxent:
            L -= loc.logQ_trans                                             # VBP divides by the transition part of Q
        G, T = L.shape[:2]
        L = L.reshape(G, T, -1)
        top = _lse(loc.logSA, -1)[..., None] if normalized else L.max(axis=-1, keepdims=True)
        out = np.log(np.matmul(np.exp(L - top), lay.rows_out) + TINY)
        if normalized:
            return out
        out -= out.max(axis=-1, keepdims=True)
        return np.maximum(out, FLOOR, out=out)

    # ---------------------------------------------------------------------------------------------- update
    def _proposals(self, msg: Messages, tau: float, window: tuple[int, int] | None = None,
                   child: bool = True) -> list[_Proposal]:
        """The updated messages of every factor on the slices ``window`` = (lo, hi) (all slices when None), computed
        from the current ones; ``child`` False skips the messages to the children."""
        K = msg.lookahead
        tot = self._totals(msg.nu)
        lam = self._parent_messages(msg, tot)
        action_tot = self._action_totals(msg.mu, K)
        out = []
        for gi, grp in enumerate(self.graph.groups):
            span = _span(grp, K, window)
            if span is None:
                continue
            loc = self._local(gi, msg, lam, tot, action_tot, tau, span)
            nu = self._to_parents(gi, loc).reshape(grp.size * grp.degree, span.T, -1) if grp.degree else None
            F = (self._to_child(gi, loc, normalized=False) if grp.kind == "transition" and child else None)
            mu = self._to_action(loc, tau) if grp.coupled else None
            out.append(_Proposal(gi, span, nu, F, mu))
        return out

    def iterate(self, msg: Messages, tau: float, damping: float) -> float:
        """One damped parallel update of every message (the flooding schedule); returns the largest change of a
        message read as a distribution (``softmax(m / tau)`` for action messages, ``softmax(m)`` otherwise), before
        damping."""
        nu_new = np.zeros_like(msg.nu)
        F_new = msg.F.copy()
        mu_new: list[np.ndarray | None] = list(msg.mu)
        for prop in self._proposals(msg, tau):
            grp, span = self.graph.groups[prop.group], prop.span
            if prop.nu is not None:
                nu_new[grp.edges, span.t0:span.t0 + span.T] = prop.nu
            if prop.F is not None:
                F_new[grp.members, span.t0 + grp.lag:span.t0 + span.T + grp.lag, :grp.card] = prop.F
            if prop.mu is not None:
                mu_new[prop.group] = prop.mu
        keep = damping
        delta = max(_prob_change(nu_new, msg.nu, 1.0), _prob_change(F_new, msg.F, 1.0))
        msg.nu = keep * msg.nu + (1 - keep) * nu_new
        msg.F = keep * msg.F + (1 - keep) * F_new
        for gi, new in enumerate(mu_new):
            old = msg.mu[gi]
            if new is not None and old is not None and old.size:
                delta = max(delta, _prob_change(new, old, tau))
                msg.mu[gi] = keep * old + (1 - keep) * new
        msg.iterations += 1
        msg.delta = delta
        msg.changes.append(delta)
        return delta

    def solve_slice(self, msg: Messages, t: int, tau: float, max_updates: int, tol: float,
                    child: bool) -> tuple[np.ndarray | None, int, float]:
        """Solve slice ``t`` with its slice messages held fixed (the forward messages ``msg.F[:, t]`` into x_t, the
        backward ones ``msg.B[:, t + 1]`` into x_{t+1}): undamped updates of the messages of the slice's factors to
        their parents and to a_t, until their summed absolute change (log units) is at most ``tol`` or after
        ``max_updates`` updates.

        Returns the proposed forward messages into x_{t+1} (n, cmax) (None unless ``child`` and t < K - 1), the
        number of updates and the last summed change."""
        if self.graph.n != self.graph.n_states:
            raise ValueError("the slice solve (sweep schedule) does not support intermediate variables")
        valid = self.graph.valid
        F_next = msg.F[:, t + 1].copy() if child and t + 1 < msg.lookahead else None
        change = np.inf
        updates = 0
        while updates < max_updates:
            change = 0.0
            last = updates + 1 == max_updates
            for prop in self._proposals(msg, tau, (t, t + 1), child=child and F_next is not None):
                grp, off = self.graph.groups[prop.group], prop.span.offset
                if prop.nu is not None:
                    new = prop.nu[:, 0]
                    change += float(np.abs(new - msg.nu[grp.edges, t])[valid[grp.parents.reshape(-1)]].sum())
                    msg.nu[grp.edges, t] = new
                if prop.mu is not None:
                    mu = msg.mu[prop.group]
                    assert mu is not None  # only coupled groups propose action messages
                    new_mu = prop.mu[:, 0]
                    change += float(np.abs(new_mu - mu[:, off]).sum())
                    mu[:, off] = new_mu
                if prop.F is not None and F_next is not None:
                    F_next[grp.members, :grp.card] = prop.F[:, 0]
            updates += 1
            if change <= tol or last:
                break
        return F_next, updates, change

    def backward_message(self, msg: Messages, t: int) -> np.ndarray:
        """(n, cmax) the backward message into x_t: the sum of the messages of slice t's factors, max-normalized."""
        E, K, C = msg.nu.shape
        out = np.asarray(self.graph.incidence @ msg.nu[:, t]).reshape(self.graph.n, C)
        out = np.where(self.graph.valid, out, FLOOR)
        return out - out.max(axis=-1, keepdims=True)

    def damp(self, old: np.ndarray, new: np.ndarray, damping: float) -> tuple[np.ndarray, float]:
        """``damping * old + (1 - damping) * new`` of slice messages (n, cmax) and the summed absolute change of
        ``new`` against ``old`` over the values the variables can take (log units, before damping)."""
        valid = self.graph.valid
        change = float(np.abs(new - old)[valid].sum())
        return np.where(valid, damping * old + (1 - damping) * new, FLOOR), change

    # ---------------------------------------------------------------------------------------------- read-out
    def action_scores(self, msg: Messages) -> np.ndarray:
        """(N_a,) Tot(a) of slice 0: tau log q(a_0) up to a constant."""
        return self._action_totals(msg.mu, msg.lookahead)[0]

    def free_energy(self, msg: Messages, tau: float) -> float:
        """The smoothed Bethe objective (log units, i.e. w * reward units) at the current pseudo-marginals.

        VBP: sum over regions of energy + weighted entropies (H(x'|p,a) and H(p) of every factor, tau H(a|p) of
        coupled ones, -(number of readers) H(x) of every variable, tau (1 - coupled factors) H(a) of every action).
        MaxEnt: expected reward under the forward marginals plus alpha times the same policy entropies.
        """
        K = msg.lookahead
        tot = self._totals(msg.nu)
        lam = self._parent_messages(msg, tot)
        action_tot = self._action_totals(msg.mu, K)
        total = 0.0
        for gi, grp in enumerate(self.graph.groups):
            span = _span(grp, K, None)
            if span is None:
                continue
            t0, T = span.t0, span.T
            loc = self._local(gi, msg, lam, tot, action_tot, tau, span)
            lse_A = _lse(loc.logSA, -1)[..., None]
            q_sc = np.exp(loc.logSA - lse_A)[:, :, None, :] * np.exp(loc.logqc)   # (G, T, C, S) q(s, c)
            if not self.maxent:
                total += self._config_entropy(gi, loc, lse_A)                   # H(p)
            if grp.kind == "transition":
                if not self.maxent:
                    q_child = np.exp(self._to_child(gi, loc, normalized=True) + loc.B)
                    total += float((q_sc * loc.logQ).sum() - (q_child * loc.B).sum())
                else:
                    total += float((q_sc * self._layouts[gi].potential[:, None]).sum())
            else:
                total += float((q_sc * loc.logQ).sum())
            if grp.coupled:
                total += tau * self._policy_entropy(grp, q_sc, loc.logqc, action_tot[t0:t0 + T], tau)
        if not self.maxent:
            b = msg.F + tot
            b = b - _lse(b, -1)[..., None]
            entropy = -(np.exp(b) * b).sum(axis=-1)                             # (n, K)
            total -= float((self.graph.children(K) * entropy).sum())
        total += tau * float(((1 - self.graph.coupled_count(K)) * self._action_entropy(action_tot, tau)).sum())
        return total

    def _config_entropy(self, gi: int, loc: _Local, lse_A: np.ndarray) -> float:
        """H(p) summed over the factors and slices of the group, q(p) = exp(A(p) - lse_A) (``lse_A`` (G, T, 1)). On a
        diagram: ``-E[log q] = -(sum_k E[lambda_k(p_k)] + E[log m_b(s)] - lse_A)`` from the parents' marginals."""
        if self._layouts[gi].diagram is None:
            logq_p = self._config_log_marginal(gi, loc) - lse_A                 # (G, T, P)
            return -float((np.exp(logq_p) * logq_p).sum())
        G, T, S = loc.logSA.shape
        lam = loc.lam.reshape(G, T, self.graph.groups[gi].degree, -1)
        q_slot = np.exp(lam + self._diagram_to_parents(gi, loc) - lse_A[..., None])        # (G, T, d, cmax)
        q_sig = np.exp(loc.logSA - lse_A)                                                   # (G, T, S)
        logmb = np.where(self._layouts[gi].present, loc.logmb, 0.0)
        return -float((q_slot * lam).sum() + (q_sig * logmb).sum() - lse_A.sum())

    def _policy_entropy(self, grp: FactorGroup, q_sc: np.ndarray, logqc: np.ndarray, action_tot: np.ndarray,
                        tau: float) -> float:
        """sum over factors and slices of H(a | p) over flat actions: H(c | p) + sum_c q(c) H(a | c), from q(s, c)
        and log q(c | s) (G, T, C, S)."""
        s = (action_tot - action_tot.max(axis=-1, keepdims=True)) / tau
        e = np.exp(s)
        s1 = np.einsum("ta,gac->gtc", e, grp.action_onehot)
        s2 = np.einsum("ta,gac->gtc", e * s, grp.action_onehot)
        within = np.where(s1 > 0, np.log(np.maximum(s1, TINY)) - s2 / np.maximum(s1, TINY), 0.0)
        q_c = q_sc.sum(axis=-1)
        return float(-(q_sc * logqc).sum() + (q_c * within).sum())

    @staticmethod
    def _action_entropy(action_tot: np.ndarray, tau: float) -> np.ndarray:
        """(K,) entropy of q(a_t) proportional to exp(Tot / tau)."""
        s = action_tot / tau
        logq = s - _lse(s, -1)[..., None]
        return -(np.exp(logq) * logq).sum(axis=-1)
