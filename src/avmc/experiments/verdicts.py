"""Verdicts on the paper's claims: how a comparison, a threshold or a trend is judged.

* comparisons (A better than B): Welch's t-test, two-sided, alpha = 0.05. "reproduced" if the
  difference is significant in the claimed direction; "not reproduced" if the point estimate goes
  the other way (significantly or not); "inconclusive" if it goes the claimed way but not
  significantly;
* thresholds (F_rep above 80 N): "reproduced" if the 95 % CI lies above, "not reproduced" if
  below, else "inconclusive";
* trends over a grid: the least-squares slope of the cell means against alpha, with its p-value,
  judged like a comparison; "beta matters less than alpha" compares the ranges of the marginal
  means (descriptive).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from avmc.evaluation.stats import Summary, welch

__all__ = ["VERDICTS", "both", "compare", "minor", "slope", "threshold"]

VERDICTS = ("reproduced", "inconclusive", "not reproduced")


def compare(a: np.ndarray, b: np.ndarray, lower_is_claimed: bool = True) -> tuple[str, str]:
    """Verdict and test text for "a is lower than b" (or higher)."""
    t, p = welch(a, b)
    if not math.isfinite(p):
        return "inconclusive", "too few values"
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    claimed = (a.mean() < b.mean()) if lower_is_claimed else (a.mean() > b.mean())
    text = f"Welch t = {t:.2f}, p = {p:.3g}"
    if not claimed:
        return "not reproduced", text
    return ("reproduced" if p < 0.05 else "inconclusive"), text


def both(*verdicts: tuple[str, str]) -> tuple[str, str]:
    order = ("not reproduced", "inconclusive", "reproduced")
    worst = min((v for v, _ in verdicts), key=order.index)
    return worst, "; ".join(t for _, t in verdicts)


def threshold(x: np.ndarray, level: float, above: bool = True) -> tuple[str, str]:
    summary = Summary.of(x)
    if summary.n < 2:
        return "inconclusive", "too few values"
    low, high = summary.mean - summary.ci95, summary.mean + summary.ci95
    text = f"95 % CI [{low:.1f}, {high:.1f}] vs {level:g}"
    if (low > level) if above else (high < level):
        return "reproduced", text
    if (high < level) if above else (low > level):
        return "not reproduced", text
    return "inconclusive", text


def slope(alphas, cells: np.ndarray, positive: bool) -> tuple[str, str]:
    """Least-squares slope of cell means (alpha x beta) against alpha."""
    cells = np.asarray(cells, dtype=float)
    x = np.repeat(np.asarray(alphas, dtype=float), cells.shape[1])
    y = cells.ravel()
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return "inconclusive", "too few cells"
    fit = stats.linregress(x[ok], y[ok])
    text = f"slope {fit.slope:.3g} per unit, p = {fit.pvalue:.3g}"
    claimed = fit.slope > 0 if positive else fit.slope < 0
    if not claimed:
        return "not reproduced", text
    return ("reproduced" if fit.pvalue < 0.05 else "inconclusive"), text


def minor(cells: np.ndarray) -> tuple[str, str]:
    """Whether the second grid axis (beta) moves the cell means less than the first (alpha)."""
    with np.errstate(all="ignore"):
        over_alpha = np.nanmean(cells, axis=1)
        over_beta = np.nanmean(cells, axis=0)
    range_alpha = float(np.nanmax(over_alpha) - np.nanmin(over_alpha))
    range_beta = float(np.nanmax(over_beta) - np.nanmin(over_beta))
    text = f"range over β {range_beta:.3g} vs over α {range_alpha:.3g}"
    return ("reproduced" if range_beta < range_alpha else "not reproduced"), text
