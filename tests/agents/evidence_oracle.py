"""Dense references for the reward-as-evidence agents (MFVI, CSVI), written from the model's definition in
``planner.agents.evidence`` and independent of the agents' grouped, vectorized code.

* ``mean_field_elbo``: the MFVI bound of given marginals, every factor's expected log taken over its dense table
  (actions expanded from the classes), the chain gates written out from their formula.
* ``exact_likelihoods``: P(O = 1 | a) for every action sequence, by enumerating the flat state space (no product
  approximation); ``chain_softened=True`` also sums out the reward variables through the softened gates.
* ``collapsed_elbo``: the CSVI bound of a product q(a) from those likelihoods.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.special import xlogy

from planner.agents.evidence import EvidenceModel
from tests.agents.mdps import flat_model


def _dense(table: np.ndarray, action_class: np.ndarray, n_parents: int) -> np.ndarray:
    """A table indexed by class on axis ``n_parents`` expanded to every flat action."""
    return np.take(table, action_class, axis=n_parents)


def _expect(log_table: np.ndarray, marginals: list[np.ndarray]) -> float:
    """sum over all configurations of prod_j marginals[j][x_j] * log_table[x]."""
    out = log_table
    for m in reversed(marginals):
        out = out @ m
    return float(out)


def gate_one(k: int, prev: int, inp: int, soften: float) -> float:
    """P(out = 1 | prev, in) of the k-th averaging gate."""
    return float(np.clip(((k - 1) * prev + inp) / k, soften, 1 - soften))


def _gate_energy(k: int, prev: np.ndarray, inp: np.ndarray, out: np.ndarray, soften: float) -> float:
    total = 0.0
    for a, b, o in itertools.product((0, 1), repeat=3):
        p_one = gate_one(k, a, b, soften)
        total += prev[a] * inp[b] * out[o] * np.log(p_one if o else 1 - p_one)
    return total


def _bern(p: float) -> np.ndarray:
    return np.array([1 - p, p])


def mean_field_elbo(evidence: EvidenceModel, mu: np.ndarray, q: np.ndarray, log_prior: np.ndarray, y: np.ndarray,
                    s: np.ndarray, c: np.ndarray) -> float:
    """The MFVI bound of marginals ``mu`` (K, n, C), ``q`` (K, N_a), ``y``, ``s`` (K, N_r), ``c`` (K + 1)."""
    mdp = evidence.mdp
    steps, n_terms = q.shape[0], evidence.n_terms
    cards = [int(v) for v in mdp.cardinality]
    marg = [[mu[t, i, :cards[i]] for i in range(mdp.n_states)] for t in range(steps)]
    total = float((q * log_prior).sum()) - float(xlogy(q, q).sum())
    for t in range(steps - 1):
        for i, tr in enumerate(mdp.transitions):
            table = np.log(_dense(tr.table, tr.action_class, len(tr.parents)))
            total += _expect(table, [marg[t][p] for p in tr.parents] + [q[t], marg[t + 1][i]])
    for t in range(steps):
        for r, (term, rho) in enumerate(zip(mdp.rewards, evidence.rho, strict=True)):
            table = np.log(np.stack([1 - rho, rho], axis=-1))
            table = _dense(table, term.action_class, len(term.parents))
            total += _expect(table, [marg[t][p] for p in term.parents] + [q[t], _bern(y[t, r])])
        for k in range(1, n_terms + 1):
            prev = _bern(1.0) if k == 1 else _bern(s[t, k - 2])
            total += _gate_energy(k, prev, _bern(y[t, k - 1]), _bern(s[t, k - 1]), evidence.soften)
        total += _gate_energy(t + 1, _bern(c[t]), _bern(s[t, -1]), _bern(c[t + 1]), evidence.soften)
    for t in range(1, steps):
        for i in range(mdp.n_states):
            total -= float(xlogy(marg[t][i], marg[t][i]).sum())
    for p in list(y.ravel()) + list(s.ravel()) + list(c[1:-1]):
        total -= float(xlogy(p, p) + xlogy(1 - p, 1 - p))
    return total


def _chain_evidence(rho_slices: np.ndarray, soften: float) -> float:
    """P(c_K = 1) through the softened gates when the slice-t reward variables are independent Bernoulli(rho)."""
    c = 1.0
    for t, rhos in enumerate(rho_slices):
        s = 1.0
        for k, rho in enumerate(rhos, start=1):
            s = sum(pa * pb * gate_one(k, a, b, soften) for a, pa in ((0, 1 - s), (1, s))
                    for b, pb in ((0, 1 - rho), (1, rho)))
        c = sum(pa * pb * gate_one(t + 1, a, b, soften) for a, pa in ((0, 1 - c), (1, c))
                for b, pb in ((0, 1 - s), (1, s)))
    return c


def exact_likelihoods(evidence: EvidenceModel, state: np.ndarray, steps: int,
                      chain_softened: bool = False) -> dict[tuple[int, ...], float]:
    """P(O = 1 | a) for every sequence of ``steps`` flat actions, from the flat state space of the softened MDP: the
    exact mean of rho (``chain_softened=False``, the CSVI agent's model) or the softened chain's P(c_K = 1)."""
    mdp = evidence.mdp
    flat = flat_model(mdp)
    rho = np.zeros((len(flat.states), mdp.n_actions, evidence.n_terms))
    for r, (term, table) in enumerate(zip(mdp.rewards, evidence.rho, strict=True)):
        for s, x in enumerate(flat.states):
            rho[s, :, r] = table[tuple(x[list(term.parents)])][term.action_class]
    start = flat.index(state)
    out = {}
    for seq in itertools.product(range(mdp.n_actions), repeat=steps):
        total = 0.0
        for traj in itertools.product(range(len(flat.states)), repeat=steps - 1):
            path = (start,) + traj
            prob = np.prod([flat.P[seq[t], path[t], path[t + 1]] for t in range(steps - 1)])
            slices = np.array([rho[path[t], seq[t]] for t in range(steps)])
            total += prob * (_chain_evidence(slices, evidence.soften) if chain_softened else slices.mean())
        out[seq] = total
    return out


def collapsed_elbo(likelihoods: dict[tuple[int, ...], float], q: np.ndarray, log_prior: np.ndarray) -> float:
    """The CSVI bound of the product ``q`` (K, N_a) for the likelihoods of every sequence."""
    steps, n_a = q.shape
    table = np.zeros((n_a,) * steps)
    for seq, p in likelihoods.items():
        table[seq] = np.log(p)
    fit = _expect(table, list(q))
    return float(fit + (q * log_prior).sum() - xlogy(q, q).sum())
