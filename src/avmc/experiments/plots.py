"""Figures from run folders: learning curves with 95 % confidence bands over seeds."""

from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

CURVE_PANELS = (
    ("return", "episode return"),
    ("final_error_m", "final error (m)"),
    ("peak_force_n", "peak repulsive force (N)"),
)


def _seed_folders(run: Path) -> list[Path]:
    if (run / "curve.csv").exists():
        return [run]
    folders = sorted(p for p in run.glob("seed-*") if (p / "curve.csv").exists())
    if not folders:
        raise ValueError(f"{run} holds no learning curve (curve.csv)")
    return folders


def _label(folder: Path) -> str:
    config = json.loads((folder / "config.json").read_text())
    return f"{config['algo']} {config['env']['configuration']}"


def _read_curve(folder: Path) -> dict[str, np.ndarray]:
    with (folder / "curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{folder / 'curve.csv'} has no finished episode yet")
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def binned(steps: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of ``values`` per step bin (NaN where a bin is empty)."""
    out = np.full(edges.size - 1, np.nan)
    index = np.clip(np.digitize(steps, edges) - 1, 0, edges.size - 2)
    for b in range(edges.size - 1):
        chosen = values[index == b]
        if chosen.size:
            out[b] = np.nanmean(chosen)
    return out


def mean_and_ci(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and 95 % CI half-width (Student t) over rows (seeds)."""
    n = np.sum(np.isfinite(samples), axis=0)
    with warnings.catch_warnings():  # empty bins and single seeds give NaN, on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(samples, axis=0)
        std = np.nanstd(samples, axis=0, ddof=1) if samples.shape[0] > 1 else np.zeros_like(mean)
    t = stats.t.ppf(0.975, np.maximum(n - 1, 1))
    half = np.where(n > 1, t * std / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, half


def plot_learning_curves(runs: list[Path], out: Path, n_bins: int = 30) -> Path:
    """Return, final error and peak F_rep against steps; one line per algorithm/configuration."""
    groups: dict[str, list[dict[str, np.ndarray]]] = {}
    for run in runs:
        for folder in _seed_folders(Path(run)):
            groups.setdefault(_label(folder), []).append(_read_curve(folder))
    max_steps = max(c["timesteps"].max() for curves in groups.values() for c in curves)
    edges = np.linspace(0, max_steps, n_bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, axes = plt.subplots(1, len(CURVE_PANELS), figsize=(5 * len(CURVE_PANELS), 3.8))
    for label, curves in sorted(groups.items()):
        for ax, (key, _) in zip(axes, CURVE_PANELS, strict=True):
            samples = np.array([binned(c["timesteps"], c[key], edges) for c in curves])
            mean, half = mean_and_ci(samples)
            ok = np.isfinite(mean)
            line, = ax.plot(centres[ok], mean[ok], label=f"{label} (n={len(curves)} seeds)")
            ax.fill_between(centres[ok], (mean - half)[ok], (mean + half)[ok],
                            color=line.get_color(), alpha=0.2)
    for ax, (_, title) in zip(axes, CURVE_PANELS, strict=True):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Learning curves (mean and 95 % CI over seeds)")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
