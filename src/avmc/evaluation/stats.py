"""Statistics of evaluation results: 95 % intervals, Welch's test, IQM with bootstrap CIs.

Two views of the same results:

* pooled: every held-out episode of every seed is one sample; mean with the Student-t 95 %
  interval (:class:`Summary`), compared with Welch's test. Episodes of one seed share a policy,
  so this treats them as more independent than they are;
* seed level, as the RL community reports it (Agarwal et al. 2021, "Deep RL at the edge of the
  statistical precipice", the ``rliable`` library): one score per seed (its mean over episodes),
  the interquartile mean (IQM) of the seed scores, and a 95 % percentile interval from a
  stratified bootstrap that resamples seeds (within each stratum, e.g. configuration).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np


def _scipy_stats():
    """scipy.stats, imported when first needed: it costs ~1 s, and `import avmc`, `avmc
    advise` or a worker that computes no interval need none of it."""
    from scipy import stats

    return stats

__all__ = ["Summary", "bootstrap_iqm", "column_mean_ci", "iqm", "paired", "welch"]

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Summary:
    """Mean with the half-width of its 95 % confidence interval (Student t) over n values.

    Non-finite values are left out (a reach time of an episode that never reached); with one
    value the half-width is NaN, with none the mean is NaN too.
    """

    mean: float
    ci95: float
    n: int

    @classmethod
    def of(cls, values) -> Summary:
        x = np.asarray(values, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return cls(math.nan, math.nan, 0)
        if x.size == 1:
            return cls(float(x[0]), math.nan, 1)
        t = _scipy_stats().t.ppf(0.5 + CONFIDENCE / 2, x.size - 1)
        half = t * x.std(ddof=1) / math.sqrt(x.size)
        return cls(float(x.mean()), float(half), int(x.size))

    def text(self, unit: str = "", digits: int = 3) -> str:
        """``0.062 ± 0.008 m (n=250)``; ``missing`` without values."""
        if self.n == 0:
            return "missing"
        ci = f" ± {self.ci95:.{digits}f}" if math.isfinite(self.ci95) else ""
        return f"{self.mean:.{digits}f}{ci}{unit} (n={self.n})"


def column_mean_ci(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and 95 % half-width (Student t) over rows (e.g. seeds x time bins);
    NaN cells are left out, a column with one value gets half-width 0."""
    samples = np.asarray(samples, dtype=float)
    n = np.sum(np.isfinite(samples), axis=0)
    with warnings.catch_warnings():  # empty columns give NaN, on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(samples, axis=0)
        std = (np.nanstd(samples, axis=0, ddof=1) if samples.shape[0] > 1
               else np.zeros_like(mean))
    t = _scipy_stats().t.ppf(0.5 + CONFIDENCE / 2, np.maximum(n - 1, 1))
    half = np.where(n > 1, t * std / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, half


def welch(a, b) -> tuple[float, float]:
    """Welch's two-sided t-test of two samples (finite values only): (t, p); NaN if either
    has fewer than two values."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size < 2 or b.size < 2:
        return math.nan, math.nan
    t, p = _scipy_stats().ttest_ind(a, b, equal_var=False)
    return float(t), float(p)


def paired(a, b) -> tuple[float, float]:
    """The paired two-sided t-test of a - b, episode by episode on the same scenarios (pairs
    with a non-finite value dropped): (t, p); NaN with fewer than two pairs or no spread."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have one shape, got {a.shape} and {b.shape}")
    d = (a - b)[np.isfinite(a - b)]
    if d.size < 2 or not np.any(d != d[0]):
        return math.nan, math.nan
    t, p = _scipy_stats().ttest_1samp(d, 0.0)
    return float(t), float(p)


def iqm(values) -> float:
    """Interquartile mean: the mean of the middle 50 % (25 % trimmed from each end)."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    return float(_scipy_stats().trim_mean(x, 0.25)) if x.size else math.nan


def bootstrap_iqm(
    strata: list[np.ndarray], reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """(IQM, low, high): the IQM of all seed scores and its 95 % stratified-bootstrap interval.

    ``strata`` holds one array of per-seed scores per stratum (a configuration, a task); each
    bootstrap replicate resamples seeds with replacement within every stratum.
    """
    strata = [np.asarray(s, dtype=float)[np.isfinite(s)] for s in strata]
    strata = [s for s in strata if s.size]
    if not strata:
        return math.nan, math.nan, math.nan
    point = iqm(np.concatenate(strata))
    rng = np.random.default_rng(seed)
    samples = np.empty((reps, sum(s.size for s in strata)))
    for r in range(reps):  # the draws of one replicate after another, as they always were
        samples[r] = np.concatenate([s[rng.integers(0, s.size, s.size)] for s in strata])
    # every replicate's IQM in one call
    replicates = _scipy_stats().trim_mean(samples, 0.25, axis=1)
    low, high = np.percentile(replicates, [50 * (1 - CONFIDENCE), 50 * (1 + CONFIDENCE)])
    return point, float(low), float(high)
