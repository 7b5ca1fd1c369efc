"""Hierarchical bootstrap over seeds and frames, the same draws for every row. No torch.

Input: the per-frame additive terms of ``rows`` rows (variants), ``S`` paired seeds and ``F``
shared test frames, ``terms (rows, S, F, k)`` (see :mod:`softennet.report.frame_metrics`). One
resample draws S seed positions with replacement from the S seeds, then, for each drawn position,
F frames with replacement; every row gets the *same* seed and frame draws (that is the pairing).
The statistic of a row in a resample is the mean, over the drawn seed positions, of the metric's
value computed from that position's resampled totals. Its distribution over the resamples gives
a percentile CI (:func:`percentile_ci`) and a two-sided p-value (:func:`bootstrap_p`).

Determinism: one :class:`numpy.random.Generator` seeded with ``seed`` draws the resamples in
blocks of :data:`BLOCK` (a constant, so the result depends on neither memory nor chunking); the
resampled totals are sums in a fixed order (``numpy.einsum``, no BLAS threads), so the same inputs,
seed and numpy version give the same bytes. Memory per block: about ``BLOCK * S * F * 32`` bytes
(the frame draws, their counts and a copy).
"""
from __future__ import annotations

import math

import numpy as np

N_RESAMPLES = 10_000  # the report's number of resamples (the issue asks for at least 10,000)
BOOTSTRAP_SEED = 0  # fixed, so that a report is byte-stable
BLOCK = 256  # resamples drawn and reduced together
LEVEL = 0.95


def seed_values(terms: np.ndarray, aggregation) -> np.ndarray:
    """(rows, S, F, k) terms -> (rows, S) table values (each run over all its frames)."""
    return aggregation.value(terms.sum(axis=2))


def resample_seed_means(terms: np.ndarray, aggregation, n_resamples: int = N_RESAMPLES,
                        seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(rows, S, F, k) terms -> (n_resamples, rows) bootstrap means over seeds of the table value.

    Entry ``[r, i]`` is row i's mean over resample r's drawn seeds of the value of its resampled
    frames; NaN where the value is undefined in that resample (e.g. no lumen pixel in any drawn
    frame for a lumen IoU).
    """
    if terms.ndim != 4 or 0 in terms.shape[1:3]:
        raise ValueError(f"terms: expected (rows, seeds >= 1, frames >= 1, k), got shape {terms.shape}")
    if n_resamples < 1:
        raise ValueError(f"n_resamples: expected >= 1, got {n_resamples}")
    n_rows, n_seeds, n_frames, k = terms.shape
    # (S, rows * k, F): the frame axis contiguous, so each total is one contiguous dot product
    by_seed = np.ascontiguousarray(terms.transpose(1, 0, 3, 2)).reshape(n_seeds, n_rows * k, n_frames)
    rng = np.random.default_rng(seed)
    out = np.empty((n_resamples, n_rows))
    for start in range(0, n_resamples, BLOCK):
        size = min(BLOCK, n_resamples - start)
        drawn_seeds = rng.integers(0, n_seeds, size=(size, n_seeds)).ravel()  # (size * S,)
        counts = frame_counts(rng, size * n_seeds, n_frames)  # (size * S, F)
        totals = _resampled_totals(by_seed, drawn_seeds, counts).reshape(n_rows, k, -1).transpose(0, 2, 1)
        values = aggregation.value(totals).reshape(n_rows, size, n_seeds)
        out[start:start + size] = values.mean(axis=2).T
    return out


def frame_counts(rng: np.random.Generator, n_draws: int, n_frames: int) -> np.ndarray:
    """(n_draws, n_frames) float64: how often each frame is picked when F frames are drawn with
    replacement, independently for each of the n_draws rows (each row sums to F)."""
    picks = rng.integers(0, n_frames, size=(n_draws, n_frames))
    picks += (np.arange(n_draws) * n_frames)[:, None]
    return np.bincount(picks.ravel(), minlength=n_draws * n_frames).reshape(n_draws, n_frames).astype(np.float64)


def _resampled_totals(by_seed: np.ndarray, drawn_seeds: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """totals[j, d] = sum_f by_seed[drawn_seeds[d], j, f] * counts[d, f]: (rows * k, n_draws)."""
    totals = np.empty((by_seed.shape[1], len(drawn_seeds)))
    for s in range(by_seed.shape[0]):
        where = np.flatnonzero(drawn_seeds == s)
        if where.size:
            totals[:, where] = np.einsum("jf,df->jd", by_seed[s], counts[where])
    return totals


def percentile_ci(draws: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """Percentile interval of the finite draws: their (1 - level)/2 and (1 + level)/2 quantiles."""
    finite = draws[np.isfinite(draws)]
    if finite.size == 0:
        return math.nan, math.nan
    low, high = np.quantile(finite, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def bootstrap_p(draws: np.ndarray) -> float:
    """Two-sided bootstrap p-value of "the difference is 0" from the finite draws of a difference:
    ``min(1, 2 * min(1 + #(d <= 0), 1 + #(d >= 0)) / (R + 1))``.

    Twice the smaller tail of the bootstrap distribution beyond 0, with the +1 correction that
    counts the observed sample as one of the resamples (so p is never 0: at least 2 / (R + 1)).
    It is the p-value that inverts the percentile CI: p < 1 - level roughly when the CI excludes 0.
    """
    finite = draws[np.isfinite(draws)]
    if finite.size == 0:
        return math.nan
    below = 1 + int(np.count_nonzero(finite <= 0))
    above = 1 + int(np.count_nonzero(finite >= 0))
    return min(1.0, 2 * min(below, above) / (finite.size + 1))
