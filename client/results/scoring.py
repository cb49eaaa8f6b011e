"""The IPPC 2011 score of a board, from run means to overall scores, vectorized over a leading replicate axis.

The same functions compute the point estimate (one replicate: the sample means) and every bootstrap resample, so
the standard errors measure exactly the estimator the tables print. Shapes: B replicates, R runs, E entries,
I instances, D domains; NaN marks a missing value (no episodes, no floor, no fixed ceiling, no score).

* entry mean (B, E, I): the best mean of the entry's runs (one run per entry, or several lookaheads of a competitor
  under the best-lookahead protocol: the lookahead is chosen again in every replicate).
* ceiling (B, I): the fixed ceiling where one is known, else the best competitor mean (references never set it).
* score (B, E, I): 0 at or below the floor, else (mean - floor) / (ceiling - floor); NaN without episodes, or when
  the ceiling is not above the floor (undefined).
* an instance is scored when it has a floor and a ceiling; a domain score is the mean over the domain's scored
  instances, a competitor counting 0 where it has no (defined) score, as a missing competitor did in IPPC; a
  reference averages only the instances where it is available. The overall score is the mean of the domain scores
  (a reference's: of the domains where it is available).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """What stays fixed across replicates: the runs of each entry (indices into R), which entries compete, the
    floors and fixed ceilings per instance (NaN: none / the best competitor mean) and each instance's domain."""

    groups: tuple[np.ndarray, ...]  # E arrays of run indices
    competitor: np.ndarray          # (E,) bool
    floors: np.ndarray              # (I,)
    fixed_ceilings: np.ndarray      # (I,)
    domain_of: np.ndarray           # (I,) int in [0, D)
    n_domains: int


@dataclass(frozen=True)
class Scores:
    """Every stage of the score for B replicates."""

    means: np.ndarray     # (B, E, I)
    ceilings: np.ndarray  # (B, I)
    scored: np.ndarray    # (I,) bool, the same in every replicate
    scores: np.ndarray    # (B, E, I)
    domains: np.ndarray   # (B, E, D)
    overall: np.ndarray   # (B, E)


def entry_means(run_means: np.ndarray, groups: tuple[np.ndarray, ...]) -> np.ndarray:
    """(B, R, I) run means -> (B, E, I): per entry the best of its runs (NaN only where none has episodes)."""
    return np.stack([np.fmax.reduce(run_means[:, g, :], axis=1) for g in groups], axis=1)


def score(frame: Frame, run_means: np.ndarray) -> Scores:
    """The whole pipeline for (B, R, I) run means."""
    means = entry_means(run_means, frame.groups)
    present = ~np.isnan(means[0])                                      # (E, I)
    best = np.fmax.reduce(np.where(frame.competitor[None, :, None], means, np.nan), axis=1)  # (B, I)
    ceilings = np.where(np.isnan(frame.fixed_ceilings), best, frame.fixed_ceilings)
    scored = ~np.isnan(frame.floors) & ~np.isnan(ceilings[0])
    floor = frame.floors[None, None, :]
    ceiling = ceilings[:, None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ceiling > floor, (means - floor) / (ceiling - floor), np.nan)
    scores = np.where(means <= floor, 0.0, ratio)
    scores = np.where(present[None] & scored[None, None], scores, np.nan)

    n_rep, n_entries = means.shape[:2]
    domains = np.full((n_rep, n_entries, frame.n_domains), np.nan)
    for d in range(frame.n_domains):
        here = scored & (frame.domain_of == d)
        if not here.any():
            continue
        block = scores[:, :, here]                                      # (B, E, n_d)
        defined = ~np.isnan(block)
        counted = np.where(defined, block, 0.0)
        competitor_mean = counted.sum(axis=2) / here.sum()
        with np.errstate(invalid="ignore", divide="ignore"):
            reference_mean = counted.sum(axis=2) / defined.sum(axis=2)  # NaN where nothing is available
        domains[:, :, d] = np.where(frame.competitor[None, :], competitor_mean, reference_mean)
    counts = (~np.isnan(domains)).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        overall = np.where(counts > 0, np.nansum(domains, axis=2) / counts, np.nan)
    return Scores(means, ceilings, scored, scores, domains, overall)
