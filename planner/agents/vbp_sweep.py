"""The sweep schedule's slice solve with every factor of the slice in one set of arrays (``SliceSolver``).

``VBPKernel.solve_slice`` updates the factors of slice t group by group, each update computing the totals, parent
messages and action totals of all K slices and some 80 numpy operations per group; on the IPPC instances the arrays
are tiny (game_of_life_5: 5 groups, 2,700 configurations), so a decision of ``preset=paper`` (about 400 outer
iterations x 17 slice solves x 1-2 updates) is numpy call overhead. ``SliceSolver`` computes the same update of the
same messages on slice t only, with the factors of all groups of the slice laid out together:

* configurations flat over the factors (``j``, with their signature), the messages from the parents ``M(j) =
  sum_k lambda_k(p_k)`` as one matrix product per group, the per-signature sums ``sum_{j in s} exp M(j)`` as one
  bincount;
* per factor, classes and signatures padded to the slice's largest (``(N_f, C, S)``: padded classes have log
  potential -inf, padded signatures a log sum -inf, so neither carries weight);
* the messages to the parents as one matrix product per group, to the action and to the children as dense
  operations on ``(N_f, C, S)``; the slice's own message totals as one product with ``readers``;
* ``logQ`` of the transitions read the slice's backward messages ``B[:, t + 1]``, held fixed during a solve, so it is
  computed once per solve instead of once per update; the messages to the children only on the solve's last update
  (the only one whose proposal is returned).

The formulas are the kernel's (``planner.agents.vbp_kernels``, VBP mode): the results agree with
``VBPKernel.solve_slice`` up to float rounding (sums in another order, ``exp(sum)`` for a product of exponentials),
tested in tests/agents/test_vbp_sweep.py. Supported when every variable takes every one of ``cmax`` values and no
factor has parents whose weights may leave the normal float range (``_Layout.checked``); otherwise the agent uses
the kernel's solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.agents.vbp_kernels import FLOOR, PARENT_FLOOR, TINY, Messages, VBPKernel


@dataclass(frozen=True)
class _SliceLayout:
    """Every factor of the groups active on a slice, N_f of them, classes padded to C and signatures to S.

    ``groups``: (group index, first factor position f, G, C) of each active group. ``edges`` (N_e,): the slice's
    edges (every edge of the active groups, in order) and ``edge_var`` (N_e,) their variables. ``blocks``: per active
    group with parents (edge position e0, G, d, first configuration j0, P, the kernel's ``config_map`` (P, d*cmax) or
    (G, P, d*cmax) and its transpose): configuration j0 + g * P + p is configuration p of the group's factor g, its
    edges e0 + g * d .. e0 + g * d + d - 1. ``config_sig`` (N_j,): ``f * S + s`` of each configuration. ``present``
    (N_f, S); ``potential`` (N_f, C, S) weighted shifted rewards, -inf on padded classes; ``coupled`` (N_f,);
    ``class_map`` (N_f * C, N_a) flat action -> (factor, class) for coupled factors (0 else); ``real_class`` (N_f, C).
    Transitions: ``trans`` (N_t,) their factor positions, ``child`` (N_t,) their child variables, ``rows`` (N_t, C, S,
    cmax) P(x' | s, c) (0 on padding). ``degree`` (N_f,) parents per factor. ``readers`` (N_e, N_e): 1 where two
    edges read the same variable, so ``readers @ nu`` is the total ``tot`` of the edges' variables (the edges of
    groups not on the slice carry uniform messages, 0, in the sweep schedule).
    """

    groups: tuple[tuple[int, int, int, int], ...]
    edges: np.ndarray
    edge_var: np.ndarray
    blocks: tuple[tuple[int, int, int, int, int, np.ndarray, np.ndarray], ...]
    config_sig: np.ndarray
    present: np.ndarray
    potential: np.ndarray
    coupled: np.ndarray
    class_map: np.ndarray
    real_class: np.ndarray
    trans: np.ndarray
    child: np.ndarray
    rows: np.ndarray
    degree: np.ndarray
    readers: np.ndarray

    @property
    def n_factors(self) -> int:
        return int(self.present.shape[0])


class SliceSolver:
    """``VBPKernel.solve_slice`` of the sweep schedule (VBP mode) on one slice's fused arrays (module docstring)."""

    def __init__(self, kernel: VBPKernel) -> None:
        if not self.supports(kernel):
            raise ValueError("SliceSolver needs VBP mode, every value valid, no checked parent weights and no diagram")
        self.kernel = kernel
        self._layouts: dict[tuple[int, ...], _SliceLayout] = {}

    @staticmethod
    def supports(kernel: VBPKernel) -> bool:
        """Whether the fused solve applies: VBP mode, every variable with ``cmax`` values, no checked group, no
        group on a decision diagram, no intermediate variables."""
        return (not kernel.maxent and bool(kernel.graph.valid.all()) and kernel.graph.n == kernel.graph.n_states
                and not any(lay.checked or lay.diagram is not None for lay in kernel._layouts))

    def _layout(self, active: tuple[int, ...]) -> _SliceLayout:
        if active not in self._layouts:
            self._layouts[active] = self._build(active)
        return self._layouts[active]

    def _build(self, active: tuple[int, ...]) -> _SliceLayout:
        kernel, graph = self.kernel, self.kernel.graph
        cmax = graph.cmax
        groups = [graph.groups[gi] for gi in active]
        lays = [kernel._layouts[gi] for gi in active]
        C = max(grp.n_classes for grp in groups)
        S = max(lay.n_signatures for lay in lays)
        n_f = sum(grp.size for grp in groups)
        edges = np.concatenate([np.arange(grp.edges.start, grp.edges.stop) for grp in groups]).astype(np.int64)
        present = np.zeros((n_f, S), dtype=bool)
        potential = np.full((n_f, C, S), -np.inf)
        coupled = np.zeros(n_f, dtype=bool)
        class_map = np.zeros((n_f, C, graph.n_actions))
        real_class = np.zeros((n_f, C), dtype=bool)
        blocks = []
        config_sig: list[np.ndarray] = []
        trans: list[int] = []
        child: list[int] = []
        rows: list[np.ndarray] = []
        meta = []
        f0 = e0 = j0 = 0
        for gi, grp, lay in zip(active, groups, lays, strict=True):
            G, Cg, Sg, P, d = grp.size, grp.n_classes, lay.n_signatures, grp.n_configs, grp.degree
            meta.append((gi, f0, G, Cg))
            label = lay.label if lay.label.ndim == 1 else None
            if d:
                assert lay.config_map is not None and lay.config_map_t is not None  # supports(): no diagram
                blocks.append((e0, G, d, j0, P, lay.config_map, lay.config_map_t))
            for g in range(G):
                f = f0 + g
                lab = label if label is not None else lay.label[g] - g * Sg
                present[f, :Sg] = lay.present[g, 0]
                potential[f, :Cg] = 0.0                     # real classes: finite on padded signatures
                potential[f, :Cg, :Sg] = lay.potential[g]
                real_class[f, :Cg] = True
                coupled[f] = grp.coupled
                if grp.coupled:
                    class_map[f, :Cg] = grp.action_onehot[g].T
                config_sig.append(f * S + np.asarray(lab))
                if grp.kind == "transition":
                    assert lay.rows_out is not None  # transitions have their rows
                    trans.append(f)
                    child.append(int(grp.members[g]))
                    rr = np.zeros((C, S, cmax))
                    rr[:Cg, :Sg] = lay.rows_out[g].reshape(Cg, Sg, grp.card)
                    rows.append(rr)
                j0 += P
            f0 += G
            e0 += G * d
        return _SliceLayout(
            tuple(meta), edges, graph.edge_var[edges], tuple(blocks),
            np.concatenate(config_sig), present, potential, coupled,
            class_map.reshape(n_f * C, graph.n_actions), real_class, np.array(trans, dtype=np.int64),
            np.array(child, dtype=np.int64), np.array(rows) if rows else np.zeros((0, C, S, cmax)),
            np.concatenate([np.full(grp.size, grp.degree) for grp in groups]),
            (graph.edge_var[edges][:, None] == graph.edge_var[edges][None, :]).astype(float))

    def solve(self, msg: Messages, t: int, tau: float, max_updates: int, tol: float,
              child: bool) -> tuple[np.ndarray | None, int, float]:
        """``VBPKernel.solve_slice(msg, t, tau, max_updates, tol, child)`` (same returns, same messages updated)."""
        graph = self.kernel.graph
        assert msg.B is not None  # the sweep schedule's slice messages
        K = msg.lookahead
        active = []
        for gi, grp in enumerate(graph.groups):
            t0, T = grp.slices(K)
            if t0 <= t < t0 + T:
                active.append(gi)
        lay = self._layout(tuple(active))
        cmax, n_f = graph.cmax, lay.n_factors
        C, S = lay.potential.shape[1:]
        n_e = lay.edges.size
        # logQ: the transitions' part reads B[:, t + 1], fixed during the solve
        logQ = lay.potential.copy()
        logQ_trans = None
        if lay.trans.size:
            B = msg.B[lay.child, t + 1]                                                     # (N_t, cmax)
            top = B.max(axis=-1, keepdims=True)
            q = np.einsum("fcsx,fx->fcs", lay.rows, np.exp(B - top))
            logQ_trans = np.log(np.maximum(q, TINY)) + top[:, :, None]
            logQ[lay.trans] += logQ_trans
        F_e = msg.F[lay.edge_var, t]                                                        # (N_e, cmax)
        mu_views = []
        for gi, f0, G, Cg in lay.groups:
            mu = msg.mu[gi]
            if mu is not None:
                mu_views.append((mu, t - graph.groups[gi].slices(K)[0], f0, G, Cg))
        mu_now = np.zeros((n_f, C))
        for mu, off, f0, G, Cg in mu_views:
            mu_now[f0:f0 + G, :Cg] = mu[:, off]
        real = lay.real_class & lay.coupled[:, None]        # mu_now and mu_new are 0 elsewhere
        coupled = lay.coupled[:, None]
        fixed_qc = np.where(np.isfinite(logQ), 0.0, -np.inf)    # log q(c | s) of factors without the action
        F_next = msg.F[:, t + 1].copy() if child and t + 1 < K else None
        nu_t = msg.nu[lay.edges, t]                                                         # (N_e, cmax)
        change = np.inf
        updates = 0
        with np.errstate(invalid="ignore", divide="ignore"):    # -inf - -inf on padding, log 0 = -inf on padding
            while updates < max_updates:
                lam = (F_e + lay.readers @ nu_t) - nu_t
                lam -= lam.max(axis=-1, keepdims=True)
                np.maximum(lam, PARENT_FLOOR, out=lam)
                M = np.zeros(lay.config_sig.size)
                for e0, G, d, j0, P, _, cmt in lay.blocks:
                    lam_g = lam[e0:e0 + G * d].reshape(G, 1, d * cmax)
                    M[j0:j0 + G * P] = np.matmul(lam_g if cmt.ndim == 3 else lam_g[:, 0], cmt).reshape(-1)
                EM = np.exp(M)
                # padded signatures sum to 0 (log -inf); present ones to at least exp(d PARENT_FLOOR) > 0
                logSM = np.log(np.bincount(lay.config_sig, weights=EM, minlength=n_f * S).reshape(n_f, S))
                # the action's cavity per (factor, class)
                action_tot = mu_now.reshape(-1) @ lay.class_map                             # (N_a,)
                a_top = action_tot.max()
                class_lse = tau * np.log(lay.class_map @ np.exp((action_tot - a_top) / tau) + TINY) + a_top
                cavity = np.where(coupled, class_lse.reshape(n_f, C) - mu_now, 0.0)
                Z = (logQ + cavity[:, :, None]) / tau                                       # (N_f, C, S)
                z_top = Z.max(axis=1, keepdims=True)
                lse = np.log(np.exp(Z - z_top).sum(axis=1)) + z_top[:, 0]                   # (N_f, S)
                logqc = np.where(coupled[:, :, None], Z - lse[:, None, :], fixed_qc)
                logmb = np.where(coupled, tau * lse, logQ[:, 0, :])
                logSA = logSM + logmb
                # to the parents
                f_top = logSA.max(axis=-1)                                                  # (N_f,)
                w = EM * np.exp(logmb - f_top[:, None]).reshape(-1)[lay.config_sig]
                psums = np.empty((n_e, cmax))
                for e0, G, d, j0, P, cm, _ in lay.blocks:
                    w_g = w[j0:j0 + G * P].reshape(G, 1, P)
                    psums[e0:e0 + G * d] = np.matmul(w_g if cm.ndim == 3 else w_g[:, 0], cm).reshape(G * d, cmax)
                nu_new = np.log(psums + TINY) + np.repeat(f_top, lay.degree)[:, None] - lam
                nu_new -= nu_new.max(axis=-1, keepdims=True)
                # to the action
                X = logSA[:, None, :] + logqc
                x_top = X.max(axis=-1, keepdims=True)
                mu_new = np.where(real, tau * (np.log(np.exp(X - x_top).sum(axis=-1)) + x_top[..., 0]) - cavity,
                                  -np.inf)
                mu_new = np.where(real, mu_new - mu_new.max(axis=-1, keepdims=True), 0.0)
                change = float(np.abs(nu_new - nu_t).sum()) + float(np.abs(mu_new - mu_now).sum())
                nu_t, mu_now = nu_new, mu_new
                updates += 1
                done = change <= tol or updates == max_updates
                if done and F_next is not None and logQ_trans is not None:
                    L = (logSA[lay.trans][:, None, :] + logqc[lay.trans]) - logQ_trans       # (N_t, C, S)
                    l_top = L.max(axis=(1, 2), keepdims=True)
                    out = np.log(np.einsum("fcs,fcsx->fx", np.exp(L - l_top), lay.rows) + TINY)
                    out -= out.max(axis=-1, keepdims=True)
                    F_next[lay.child] = np.maximum(out, FLOOR)
                if done:
                    break
        msg.nu[lay.edges, t] = nu_t
        for mu, off, f0, G, Cg in mu_views:
            mu[:, off] = mu_now[f0:f0 + G, :Cg]
        return F_next, updates, change
