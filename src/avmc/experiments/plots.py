"""Figures from run folders: learning curves with 95 % bands over seeds, the actions a policy
takes over training, and the shared figure helpers.

Figures are drawn with matplotlib's object API (``matplotlib.figure.Figure``), which needs no
backend and changes no global state. Needs the ``plot`` extra: ``pip install 'avmc[plot]'``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avmc.errors import InputError
from avmc.evaluation.records import read_json, read_learning_curve
from avmc.evaluation.stats import column_mean_ci

__all__ = ["binned", "colours", "new_figure", "plot_actions", "plot_certificate",
           "plot_learning_curves", "save_figure"]

CURVE_PANELS = (
    ("return", "episode return"),
    ("final_error_m", "final error (m)"),
    ("peak_force_n", "peak repulsive force (N)"),
)


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(6.5, 4.0), **kwargs):
    """(Figure, axes array of shape (nrows, ncols)) without pyplot."""
    try:
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - an install without the extra
        raise InputError("figures need the 'plot' extra: pip install 'avmc[plot]'") from None
    fig = Figure(figsize=figsize)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    return fig, axes


def colours() -> list[str]:
    """matplotlib's default colour cycle."""
    import matplotlib

    return matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


def save_figure(fig, out: Path, dpi: int = 110) -> Path:
    out = Path(out)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def binned(steps: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of ``values`` per step bin (NaN where a bin is empty)."""
    out = np.full(edges.size - 1, np.nan)
    index = np.clip(np.digitize(steps, edges) - 1, 0, edges.size - 2)
    for b in range(edges.size - 1):
        chosen = values[index == b]
        if np.isfinite(chosen).any():
            out[b] = np.nanmean(chosen)
    return out


def seed_folders(run: Path) -> list[Path]:
    """A run folder itself, or its seed-N folders, that hold a learning curve."""
    run = Path(run)
    if (run / "curve.csv").exists():
        return [run]
    folders = sorted(p for p in run.glob("seed-*") if (p / "curve.csv").exists())
    if not folders:
        raise InputError(f"{run} holds no learning curve (curve.csv)")
    return folders


def _label(folder: Path) -> str:
    config = read_json(folder / "config.json", "run config")
    return f"{config['algo']} {config['env']['configuration']}"


def _curve(folder: Path) -> dict[str, np.ndarray]:
    curve = read_learning_curve(folder)
    if curve is None:
        raise InputError(f"{folder / 'curve.csv'} has no finished episode yet")
    return curve


def band(ax, x: np.ndarray, samples: np.ndarray, label: str, **style) -> None:
    """Mean over rows (seeds) with its 95 % band, where defined."""
    mean, half = column_mean_ci(samples)
    ok = np.isfinite(mean)
    line, = ax.plot(x[ok], mean[ok], label=label, **style)
    ax.fill_between(x[ok], (mean - half)[ok], (mean + half)[ok], color=line.get_color(),
                    alpha=0.2)


def plot_learning_curves(runs: list[Path], out: Path, n_bins: int = 30) -> Path:
    """Return, final error and peak F_rep against steps; one line per algorithm/configuration."""
    groups: dict[str, list[dict[str, np.ndarray]]] = {}
    for run in runs:
        for folder in seed_folders(Path(run)):
            groups.setdefault(_label(folder), []).append(_curve(folder))
    max_steps = max(c["timesteps"].max() for curves in groups.values() for c in curves)
    edges = np.linspace(0, max_steps, n_bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, axes = new_figure(1, len(CURVE_PANELS), figsize=(5 * len(CURVE_PANELS), 3.8))
    for label, curves in sorted(groups.items()):
        for ax, (key, _) in zip(axes[0], CURVE_PANELS, strict=True):
            samples = np.array([binned(c["timesteps"], c[key], edges) for c in curves])
            band(ax, centres, samples, f"{label} (n={len(curves)} seeds)")
    for ax, (_, title) in zip(axes[0], CURVE_PANELS, strict=True):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Learning curves (mean and 95 % CI over seeds)")
    return save_figure(fig, out, dpi=120)


def _updates(folder: Path) -> dict[str, np.ndarray]:
    from avmc.evaluation.records import read_csv_rows

    rows = read_csv_rows(Path(folder) / "updates.csv")
    if not rows:
        raise InputError(f"{Path(folder) / 'updates.csv'} has no update yet (a run made before "
                         f"avmc logged its actions?)")
    return {k: np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows])
            for k in rows[0]}


def plot_actions(runs: list[Path], out: Path) -> Path:
    """What the policy does over training: the mean of every gain, alpha and beta per update
    (mean and 95 % CI over seeds), the policy's std and the value function's explained
    variance; one line per algorithm/configuration."""
    groups: dict[str, list[dict[str, np.ndarray]]] = {}
    for run in runs:
        folders = [Path(run)] if (Path(run) / "updates.csv").exists() else sorted(
            p for p in Path(run).glob("seed-*") if (p / "updates.csv").exists())
        if not folders:
            raise InputError(f"{run} holds no updates.csv")
        for folder in folders:
            groups.setdefault(_label(folder), []).append(_updates(folder))
    names = sorted({k[: -len("_mean")] for curves in groups.values() for c in curves
                    for k in c if k.endswith("_mean")},
                   key=lambda n: (n[:2] != "Kp", n[:2] != "Kd", n))
    panels = [*names, "policy_std", "train_explained_variance"]
    ncols = 4
    nrows = -(-len(panels) // ncols)
    fig, axes = new_figure(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows))
    for index, panel in enumerate(panels):
        ax = axes[index // ncols, index % ncols]
        key = panel if panel in ("policy_std", "train_explained_variance") else f"{panel}_mean"
        for label, curves in sorted(groups.items()):
            usable = [c for c in curves if key in c]
            if not usable:
                continue
            length = min(len(c["timesteps"]) for c in usable)
            samples = np.array([c[key][:length] for c in usable])
            band(ax, usable[0]["timesteps"][:length], samples, f"{label} (n={len(usable)})")
        unit = " (N/m)" if panel.startswith("Kp") else " (N s/m)" if panel.startswith("Kd") else ""
        ax.set(title=panel.replace("train_", "") + unit, xlabel="environment steps")
        if panel[:2] in ("Kp", "Kd"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    for index in range(len(panels), nrows * ncols):
        axes[index // ncols, index % ncols].set_visible(False)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("What the policy does over training (mean over each rollout; 95 % CI over "
                 "seeds)")
    return save_figure(fig, out, dpi=110)


def plot_certificate(report, out: Path) -> Path:
    """Where each candidate holds and fails on the workspace states: error against speed."""
    from avmc.rl.certificate import holds

    names = list(report.candidates)
    fig, axes = new_figure(1, len(names), figsize=(5.5 * len(names), 4.2))
    samples = report.workspace_samples
    for ax, name in zip(axes[0], names, strict=True):
        for label, pick, style in (
            ("outside the region", lambda s: s["where"] != "inside", dict(c="0.75", s=8)),
            ("holds", lambda s, n=name: s["where"] == "inside" and holds(n, s[f"change_{n}"]),
             dict(c="tab:green", s=10)),
            ("violated", lambda s, n=name: s["where"] == "inside"
             and not holds(n, s[f"change_{n}"]), dict(c="tab:red", s=14)),
        ):
            chosen = [s for s in samples if pick(s)]
            ax.scatter([s["error_m"] for s in chosen], [s["speed_m_s"] for s in chosen],
                       label=f"{label} ({len(chosen)})", **style)
        found = report.candidates[name].counterexamples
        ax.scatter([c.error_m for c in found], [c.speed_m_s for c in found], marker="x",
                   c="k", s=40, label=f"counterexamples ({len(found)})")
        rates = report.candidates[name]
        ax.set(xlabel="end-effector error (m)", ylabel="end-effector speed (m/s)",
               title=f"{name}: holds on {rates.workspace_rate:.0%} (workspace), "
                     f"{rates.rollout_rate:.0%} (rollouts)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, out)
