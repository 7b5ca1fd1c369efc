"""Synthetic per-frame test tables with a known true difference, for measuring the verdicts. No torch.

A simulated data set is what a report would read for one comparison: two rows (``A`` and ``B``),
each trained at ``S`` paired seeds, each run evaluated on the same ``F`` test frames, split into
sequences of consecutive frames. Per run (row r, seed s) and frame f in sequence q:

- depth (``abs_rel``, a mean over frames)::

      value = base + difficulty[f] + delta[r] + u[r, s] + v[r, s, q] + e[r, s, f]

  ``difficulty``: a frame's hardness, shared by every run (cancels in a paired difference);
  ``delta``: the row's true effect (``true_diff`` = delta[A] - delta[B]); ``u``: the run's training
  effect (sd ``seed_sd``); ``v``: a per-run offset of each sequence (sd ``sequence_sd``); ``e``:
  AR(1) noise along the frames of a sequence (marginal sd ``frame_sd``, lag-1 correlation ``rho``);
- lumen: the same structure on the logit of a pixel's chance of being labelled right, over
  ``pixels`` pixels per frame of which a shared, per-frame share is lumen; binomial confusion
  counts ``lumen_tp, lumen_fn, lumen_fp, lumen_tn`` (the lumen IoU is a ratio of summed counts).
  Rows differ on the logit scale only by ``true_diff_logit``; at 0 the true IoU difference is 0.

``seed_sd`` is set as ``seed_ratio`` times the frame-level sd of a run's table value (the spread
that the frames alone give a run's value: sequence offsets plus AR(1) noise, computed exactly),
so ``seed_ratio`` 0 means training adds nothing and 4 is about what the committed runs show.

:func:`simulate` draws many data sets at once; :meth:`Simulated.runs` gives one data set as the
report's input (row -> seed -> :class:`~softennet.report.frame_metrics.FrameTable`), and
:func:`seed_differences` the per-seed paired differences of all data sets through the report's
own functions (:func:`~softennet.report.frame_metrics.stack_terms`,
:func:`~softennet.report.verdicts.seed_values`), with the frames of all data sets side by side.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Optional, Sequence

import numpy as np

from softennet.metric_registry import DEFAULT_METRIC
from softennet.report.frame_metrics import FrameTable, MetricStat, default_metric_stats, stack_terms
from softennet.report.seed_stats import judge_from_p, t_arrays, tost_arrays
from softennet.report.verdicts import seed_values

DEPTH = DEFAULT_METRIC  # the simulated depth metric: the registry's default (abs_rel), a mean over frames

ROWS = ("A", "B")


@dataclass(frozen=True)
class Scenario:
    """One simulated setting (see the module doc); depth values are in abs_rel units."""

    n_seeds: int
    true_diff: float = 0.0  # depth: A's expected table value minus B's (exact)
    true_diff_logit: float = 0.0  # lumen: A's logit effect minus B's (IoU difference 0 when 0)
    rho: float = 0.0
    seed_ratio: float = 4.0
    n_sequences: int = 4
    frames_per_sequence: int = 10
    base: float = 0.13
    difficulty_sd: float = 0.04
    sequence_sd: float = 0.004
    frame_sd: float = 0.03
    lumen_logit: float = 1.7  # about 0.85 of the lumen pixels right
    logit_scale: float = 10.0  # logit-scale sds are the depth ones times this
    false_positive: float = 0.05  # chance of a wall pixel labelled lumen
    pixels: int = 400

    @property
    def n_frames(self) -> int:
        return self.n_sequences * self.frames_per_sequence

    @property
    def frame_level_sd(self) -> float:
        """sd of a run's depth table value over its frames from sequence offsets and AR(1) noise."""
        lags = np.abs(np.subtract.outer(np.arange(self.frames_per_sequence), np.arange(self.frames_per_sequence)))
        ar_sum = float((self.rho ** lags).sum())
        variance = (self.sequence_sd ** 2 / self.n_sequences
                    + self.frame_sd ** 2 * ar_sum / (self.n_sequences * self.frames_per_sequence ** 2))
        return math.sqrt(variance)

    @property
    def seed_sd(self) -> float:
        return self.seed_ratio * self.frame_level_sd


@dataclass(frozen=True)
class Simulated:
    """Data sets drawn from one :class:`Scenario`: ``columns`` name -> (n_sets, 2, S, F) per-frame
    values (rows A, B; seeds 0..S-1); ``frames``: the F frame keys (sequence, index)."""

    scenario: Scenario
    columns: Mapping[str, np.ndarray]
    frames: tuple[tuple[str, int], ...]

    @property
    def n_sets(self) -> int:
        return next(iter(self.columns.values())).shape[0]

    def runs(self, i: int) -> dict[str, dict[int, FrameTable]]:
        """Data set ``i`` as the report reads it: row label -> seed -> FrameTable."""
        return {row: {s: FrameTable(self.frames, {k: v[i, r, s] for k, v in self.columns.items()},
                                    f"simulated set {i}, row {row}, seed {s}")
                      for s in range(self.scenario.n_seeds)}
                for r, row in enumerate(ROWS)}


def _ar1(rng: np.random.Generator, shape: tuple, length: int, rho: float, sd: float) -> np.ndarray:
    """(*shape, length) stationary AR(1) series with marginal sd ``sd`` and lag-1 correlation ``rho``."""
    out = np.empty(shape + (length,))
    out[..., 0] = rng.normal(0.0, sd, shape)
    innovation = sd * math.sqrt(1 - rho ** 2)
    for t in range(1, length):
        out[..., t] = rho * out[..., t - 1] + rng.normal(0.0, innovation, shape)
    return out


def _run_noise(rng: np.random.Generator, sc: Scenario, n_sets: int, scale: float = 1.0) -> np.ndarray:
    """(n_sets, 2, S, F) training + sequence + AR(1) frame noise of every run, times ``scale``."""
    runs = (n_sets, 2, sc.n_seeds)
    seed = rng.normal(0.0, sc.seed_sd, runs)[..., None] if sc.seed_ratio > 0 else np.zeros(runs + (1,))
    sequence = np.repeat(rng.normal(0.0, sc.sequence_sd, runs + (sc.n_sequences,)), sc.frames_per_sequence, -1)
    frames = _ar1(rng, runs + (sc.n_sequences,), sc.frames_per_sequence, sc.rho, sc.frame_sd).reshape(runs + (-1,))
    return scale * (seed + sequence + frames)


def simulate(scenario: Scenario, n_sets: int, rng: np.random.Generator, lumen: bool = True) -> Simulated:
    """``n_sets`` independent data sets of ``scenario``: the depth column and, with ``lumen``, the
    confusion counts (leaving them out draws less)."""
    sc = scenario
    shape = (n_sets, 1, 1, sc.n_frames)  # shared by the runs of a data set
    row_effect = np.array([0.5, -0.5])[None, :, None, None]
    difficulty = rng.normal(0.0, sc.difficulty_sd, shape)
    depth = sc.base + difficulty + row_effect * sc.true_diff + _run_noise(rng, sc, n_sets)
    frames = tuple((f"seq{q}", i) for q in range(sc.n_sequences) for i in range(sc.frames_per_sequence))
    if not lumen:
        return Simulated(sc, {DEPTH: depth}, frames)
    logit = (sc.lumen_logit + sc.logit_scale * difficulty + row_effect * sc.true_diff_logit
             + _run_noise(rng, sc, n_sets, sc.logit_scale))
    full = (n_sets, 2, sc.n_seeds, sc.n_frames)
    pixels = np.broadcast_to(np.round(sc.pixels * rng.uniform(0.15, 0.45, shape)), full)
    tp = rng.binomial(pixels.astype(np.int64), 1.0 / (1.0 + np.exp(-logit))).astype(np.float64)
    fp = rng.binomial((sc.pixels - pixels).astype(np.int64), sc.false_positive).astype(np.float64)
    columns = {DEPTH: depth, "lumen_tp": tp, "lumen_fn": pixels - tp, "lumen_fp": fp,
               "lumen_tn": sc.pixels - pixels - fp}
    return Simulated(sc, columns, frames)


def seed_differences(sim: Simulated, stat: MetricStat) -> np.ndarray:
    """(n_sets, S) per-seed paired differences ``A - B`` of ``stat``'s table value for every data set.

    The frames of all data sets are laid side by side in one FrameTable per (row, seed), read by
    :func:`~softennet.report.frame_metrics.stack_terms` and reduced per data set by
    :func:`~softennet.report.verdicts.seed_values`, as the report reduces one run's frames."""
    sc, n_sets = sim.scenario, sim.n_sets
    keys = _side_by_side(sim.frames, n_sets)
    tables = [FrameTable(keys, {k: v[:, r, s].reshape(-1) for k, v in sim.columns.items()},
                         f"simulated row {row}, seed {s}")
              for r, row in enumerate(ROWS) for s in range(sc.n_seeds)]
    names = [t.where for t in tables]
    terms = stack_terms(tables, stat.aggregation, names)  # (2 S, n_sets F, k)
    terms = terms.reshape(2, sc.n_seeds, n_sets, sc.n_frames, -1).transpose(2, 0, 1, 3, 4)
    values = seed_values(terms, stat.aggregation)  # (n_sets, 2, S)
    return values[:, 0] - values[:, 1]


@lru_cache(maxsize=8)
def _side_by_side(frames: tuple, n_sets: int) -> tuple:
    """The frame keys of ``n_sets`` data sets in one table: ``("set<j>/<sequence>", index)``."""
    return tuple((f"set{j}/{name}", i) for j in range(n_sets) for name, i in frames)


# ---------------------------------------------------------------------------------------------
# measuring the verdicts on simulated data sets (the calibration tests and docs/verdicts.md's table)


def single_verdicts(d: np.ndarray, direction: str, margin=None, alpha: float = 0.05) -> list[str]:
    """The verdict of each data set's comparison judged alone (a family of one): (n_sets, S)
    per-seed differences -> words, through :func:`~softennet.report.seed_stats.judge_from_p`."""
    t = t_arrays(d)
    tost = tost_arrays(d, margin) if margin is not None else [None] * len(d)
    return [judge_from_p([p], [diff], [None if q is None else float(q)], [direction], [d.shape[1]], alpha)[0].verdict
            for p, diff, q in zip(t["p"], t["diff"], tost)]


def coverage(d: np.ndarray, truth: float, level: float = 0.95) -> float:
    """Share of the data sets whose t interval of the mean of ``d`` (n_sets, S) holds ``truth``."""
    t = t_arrays(d, level)
    return float(np.mean((t["low"] <= truth) & (truth <= t["high"])))


def false_verdict_share(words: Sequence[str]) -> float:
    """Share of ``supported`` / ``contradicted`` (false verdicts where the truth is no difference)."""
    return float(np.mean([w in ("supported", "contradicted") for w in words]))


def null_reports(scenario: Scenario, n_comparisons: int, n_reports: int, rng: np.random.Generator,
                 margin: Optional[float] = None, alpha: float = 0.05) -> tuple[float, float]:
    """(share of reports with a false verdict, mean number of ``equivalent`` per report) over
    ``n_reports`` reports of ``n_comparisons`` primary depth comparisons at a true difference of 0,
    each report one family (:func:`~softennet.report.seed_stats.judge_from_p`)."""
    stat = default_metric_stats()[DEPTH]
    d = np.stack([seed_differences(simulate(scenario, n_reports, rng, lumen=False), stat)
                  for _ in range(n_comparisons)], axis=1)  # (reports, comparisons, S)
    t = t_arrays(d)
    tost = tost_arrays(d, margin) if margin is not None else np.full(d.shape[:2], np.nan)
    false = equivalent = 0
    for r in range(n_reports):
        words = [j.verdict for j in judge_from_p(
            list(t["p"][r]), list(t["diff"][r]), [None if margin is None else float(q) for q in tost[r]],
            [stat.direction] * n_comparisons, [scenario.n_seeds] * n_comparisons, alpha)]
        false += any(w in ("supported", "contradicted") for w in words)
        equivalent += words.count("equivalent")
    return false / n_reports, equivalent / n_reports


def d_sd(scenario: Scenario) -> float:
    """The true sd of a depth per-seed paired difference: sqrt(2 (seed_sd^2 + frame_level_sd^2))."""
    return math.sqrt(2 * (scenario.seed_sd ** 2 + scenario.frame_level_sd ** 2))


__all__ = ["Scenario", "Simulated", "simulate", "seed_differences", "ROWS", "single_verdicts",
           "coverage", "false_verdict_share", "null_reports", "d_sd"]
