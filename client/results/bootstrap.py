"""Bootstrap over episodes: resampled run means, standard errors of the scores, and ranks only where resolved.

Resampling: for each instance, B rows of episode positions are drawn uniformly with replacement, and every run on
that instance uses the same rows (its returns in episode-index order, position k of a run with n episodes taken as
``floor(u * n)`` for the same uniform u; the uniforms of an instance come from the seed and the instance name
alone). Episode e of an instance has the same simulator seed for every run, so the
resample keeps the common random numbers and the differences between entries are paired; when the runs of an
instance hold different numbers of episodes the pairing is approximate, each run's own resample stays valid.

Rank rule (``RANK_RULE``): B is ahead of A when overall_B - overall_A > Z * SE(overall_B - overall_A), the SE of the
difference taken from the same resamples; the rank of A is 1 + the number of entries ahead of it. Entries not
resolved from each other can share a rank; an entry without a standard error gets none.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence

import numpy as np

Z = 2.0
RANK_RULE = (f"B ranks ahead of A when overall(B) - overall(A) > {Z:g} x SE(overall(B) - overall(A)), the SE of the "
             "difference from the same bootstrap resamples (paired: the same resampled episodes for both); the rank "
             "of A is 1 + the number of entries ahead of it, so entries not resolved from each other share a rank")


def instance_generator(seed: int, instance: str) -> np.random.Generator:
    """The resampling stream of one instance: a function of the seed and the instance name only."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(instance.encode())]))


def resample_means(returns: Mapping[tuple[int, int], np.ndarray], n_runs: int, instances: Sequence[str],
                   n_resamples: int, seed: int) -> np.ndarray:
    """(B, R, I) means of resampled returns; ``returns[r, i]`` holds run r's returns on instance i ``(n,)`` in
    episode-index order. NaN where a run has no episodes. The uniforms of an instance are drawn position by position
    from ``instance_generator``, so a run's resample depends only on the seed, the instance and its own returns:
    adding a run (a reference, say) changes no other run's resample."""
    out = np.full((n_resamples, n_runs, len(instances)), np.nan)
    for i, instance in enumerate(instances):
        here = [(r, returns[r, i]) for r in range(n_runs) if (r, i) in returns]
        if not here:
            continue
        longest = max(len(v) for _, v in here)
        u = instance_generator(seed, instance).random((longest, n_resamples)).T  # (B, n): column k = position k
        for r, values in here:
            positions = (u[:, :len(values)] * len(values)).astype(np.intp)  # (B, n) in [0, n)
            out[:, r, i] = values[positions].mean(axis=1)
    return out


def standard_errors(replicates: np.ndarray) -> np.ndarray:
    """Standard deviation over the leading axis (ddof 1), NaN where any replicate is undefined."""
    with np.errstate(invalid="ignore"):
        return np.std(replicates, axis=0, ddof=1)


def resolved_ranks(point: np.ndarray, replicates: np.ndarray, eligible: np.ndarray) -> list[int | None]:
    """Ranks by ``RANK_RULE`` of the ``eligible`` entries (E,) given point scores (E,) and replicates (B, E)."""
    ranks: list[int | None] = [None] * len(point)
    candidates = [e for e in range(len(point)) if eligible[e]]
    for a in candidates:
        ahead = 0
        for b in candidates:
            if b == a:
                continue
            diff = point[b] - point[a]
            se = float(np.std(replicates[:, b] - replicates[:, a], ddof=1))
            ahead += bool(diff > Z * se)
        ranks[a] = 1 + ahead
    return ranks
