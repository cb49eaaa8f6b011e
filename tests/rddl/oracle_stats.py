"""Binomial comparisons of sampled next-state frequencies against model probabilities, with a stated
family-wise false-alarm rate.

For each comparison the count ``k`` of true samples out of ``n`` is tested against ``Binomial(n, p)`` with the
two-sided "doubling" p-value ``min(1, 2 min(P(X <= k), P(X >= k)))`` (conservative). Deterministic entries
(p = 0 or 1) can never produce a false alarm, so any deviation there fails; the stochastic ones are compared at
level ``alpha / m`` (Bonferroni, m = number of stochastic comparisons), which bounds the probability that a
correct model fails the whole check by ``alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

FAMILY_ALPHA = 1e-3


def binomial_pvalues(k: np.ndarray, n: int | np.ndarray, p: np.ndarray) -> np.ndarray:
    """Two-sided doubling p-values, elementwise over ``k`` and ``p`` (same shape)."""
    k = np.asarray(k)
    p = np.clip(np.asarray(p, dtype=float), 0.0, 1.0)
    low = stats.binom.cdf(k, n, p)
    high = stats.binom.sf(k - 1, n, p)
    return np.minimum(1.0, 2.0 * np.minimum(low, high))


def two_sample_pvalues(k1: np.ndarray, n1: int, k2: np.ndarray, n2: int) -> np.ndarray:
    """Two-sided doubling p-values of Fisher's exact test that ``k1/n1`` and ``k2/n2`` share one rate."""
    k1, k2 = np.asarray(k1), np.asarray(k2)
    dist = stats.hypergeom(n1 + n2, k1 + k2, n1)
    return np.minimum(1.0, 2.0 * np.minimum(dist.cdf(k1), dist.sf(k1 - 1)))


@dataclass(frozen=True)
class Comparison:
    """Result of comparing counts ``(P, V)`` with probabilities ``(P, V)``: ``failed`` mask and a summary."""

    failed: np.ndarray
    pvalues: np.ndarray
    threshold: float
    n_stochastic: int
    n_deterministic: int

    @property
    def ok(self) -> bool:
        return not bool(self.failed.any())


def compare(counts: np.ndarray, n: int, p: np.ndarray, alpha: float = FAMILY_ALPHA,
            mask: np.ndarray | None = None) -> Comparison:
    """Compare sampled ``counts`` (out of ``n``) with probabilities ``p``; only entries where ``mask`` is true."""
    counts, p = np.asarray(counts), np.asarray(p, dtype=float)
    mask = np.ones(p.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    stochastic = mask & (p > 0.0) & (p < 1.0)
    m = int(stochastic.sum())
    threshold = alpha / max(m, 1)
    pvalues = binomial_pvalues(counts, n, p)
    failed = mask & np.where(stochastic, pvalues < threshold, counts != np.round(p * n))
    return Comparison(failed=failed, pvalues=pvalues, threshold=threshold, n_stochastic=m,
                      n_deterministic=int((mask & ~stochastic).sum()))
