"""Every figure avmc draws: from run folders (learning curves with 95 % bands over seeds, the
actions a policy takes over training), of a certificate, of a robustness sweep, and the study's
figures (Figs. 3-10 of REPORT.md); and the shared figure helpers.

Figures are drawn with matplotlib's object API (``matplotlib.figure.Figure``), which needs no
backend and changes no global state. Needs the ``plot`` extra: ``pip install 'avmc[plot]'``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from avmc.envs.readings import reading_settings
from avmc.errors import InputError, needs_extra
from avmc.evaluation.records import read_record
from avmc.evaluation.stats import Summary, column_mean_ci
from avmc.experiments.spec import CONFIGURATIONS, HEATMAP_CONFIGURATION, STAGES
from avmc.rl.run import run_folders

if TYPE_CHECKING:
    from avmc.experiments.results import Results

__all__ = ["ABLATION", "FIGURES", "binned", "colours", "draw_study_figures", "new_figure",
           "plot_actions", "plot_certificate", "plot_learning_curves", "plot_robustness",
           "plot_simplex_gains", "save_figure"]

FIGURES = ("fig3_error_vs_time.png", "fig4_baseline_vs_ours.png", "fig5_learning_curves.png",
           "fig6_configurations.png", "fig7_heatmaps.png", "fig8_ablation.png",
           "fig9_readings.png", "fig10_text_behaviour.png")
CURVE_PANELS = (
    ("return", "episode return"),
    ("final_error_m", "final error (m)"),
    ("peak_force_n", "peak repulsive force (N)"),
)


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(6.5, 4.0), **kwargs):
    """(Figure, axes array of shape (nrows, ncols)) without pyplot."""
    try:
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - an install without the extra
        raise needs_extra(err) from None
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


def _label(folder: Path) -> str:
    path = folder / "config.json"
    config = read_record(path, "run config", required={"algo": str, "env": dict})
    if not isinstance(configuration := config["env"].get("configuration"), str):
        raise InputError(f"run config {path} names no node configuration (env.configuration)")
    return f"{config['algo']} {configuration}"


def _no_steps(folder: Path) -> None:
    """InputError for a finished run of 0 PPO steps (a conditioned run's distilled start)."""
    config = read_record(folder / "config.json", "run config")
    if config.get("total_steps") == 0:
        raise InputError(f"{folder} trained no PPO step (a conditioned run's distilled start): "
                         f"it has no curve or updates to plot; avmc report-conditioned shows "
                         f"its gains, or train it on with --resume {folder} --steps N")


def _curve(folder: Path) -> dict[str, np.ndarray]:
    """A run's learning curve (a refinement stage's: the stages up to it, joined)."""
    from avmc.rl.run import MODEL_FILE, learning_curve

    curve = learning_curve(folder)
    if curve is None:
        _no_steps(folder)
        finished = (folder / MODEL_FILE).exists()
        raise InputError(f"{folder / 'curve.csv'} has no finished episode"
                         + (": the run finished before any env's episode did (train longer)"
                            if finished else " yet"))
    return curve


def band(ax, x: np.ndarray, samples: np.ndarray, label: str, **style) -> None:
    """Mean over rows (seeds) with its 95 % band, where defined."""
    mean, half = column_mean_ci(samples)
    ok = np.isfinite(mean)
    line, = ax.plot(x[ok], mean[ok], label=label, **style)
    ax.fill_between(x[ok], (mean - half)[ok], (mean + half)[ok], color=line.get_color(),
                    alpha=0.2)


def run_groups(runs: list[Path], labels: list[str] | None, record: str, read
               ) -> dict[str, list[dict[str, np.ndarray]]]:
    """One group per run folder given (its seeds pooled), in the order given, labelled by
    ``labels`` or by the folder with its algorithm and nodes (as TensorBoard and rl-zoo3 plot
    one line per experiment): two experiments are never merged into one line."""
    if labels is not None and len(labels) != len(runs):
        raise InputError(f"--label: give one label per run folder ({len(runs)}), got "
                         f"{len(labels)}")
    groups: dict[str, list[dict[str, np.ndarray]]] = {}
    for i, run in enumerate(runs):
        folders = run_folders(Path(run), record)
        label = (labels[i] if labels is not None
                 else f"{Path(run).name or run} ({_label(folders[0])})")
        if label in groups:  # the same name twice: the paths tell them apart
            label = f"{run} ({_label(folders[0])})"
        if label in groups:
            raise InputError(f"{run} is given twice")
        groups[label] = [read(folder) for folder in folders]
    return groups


def plot_learning_curves(runs: list[Path], out: Path, n_bins: int = 30,
                         labels: list[str] | None = None) -> Path:
    """Return, final error and peak F_rep against steps; one line per run folder given."""
    groups = run_groups(runs, labels, "curve.csv", _curve)
    max_steps = max(c["timesteps"].max() for curves in groups.values() for c in curves)
    edges = np.linspace(0, max_steps, n_bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, axes = new_figure(1, len(CURVE_PANELS), figsize=(5 * len(CURVE_PANELS), 3.8))
    for label, curves in groups.items():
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
    from avmc.evaluation.records import read_numeric_csv

    columns = read_numeric_csv(Path(folder) / "updates.csv", ("timesteps",))
    if columns is None:
        _no_steps(Path(folder))
        raise InputError(f"{Path(folder) / 'updates.csv'} has no update yet (a run made before "
                         f"avmc logged its actions?)")
    return columns


def plot_actions(runs: list[Path], out: Path, labels: list[str] | None = None) -> Path:
    """What the policy does over training: the mean of every gain, alpha and beta per update
    (mean and 95 % CI over seeds), the policy's std and the value function's explained
    variance; one line per run folder given."""
    groups = run_groups(runs, labels, "updates.csv", _updates)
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
        for label, curves in groups.items():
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


def plot_robustness(rows: list[dict], out: Path) -> Path:
    """Final error against disturbance size, one panel per disturbance; dashed: filter on."""
    from avmc.experiments.robustness import LEVELS, UNITS

    names = [n for n in LEVELS if any(r["disturbance"] == n for r in rows)]
    fig, axes = new_figure(1, len(names), figsize=(4 * len(names), 3.4))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    cycle = colours()
    for ax, name in zip(axes[0], names, strict=True):
        for i, controller in enumerate(controllers):
            for safety_filter, style in (("none", "-"), ("tank", "--")):
                chosen = sorted((r for r in rows if r["disturbance"] == name
                                 and r["controller"] == controller
                                 and r["safety_filter"] == safety_filter),
                                key=lambda r: r["level"])
                if not chosen:
                    continue
                x = [r["level"] for r in chosen]
                y = np.array([r["final_error_m"] for r in chosen])
                ci = np.array([r["final_error_ci95"] for r in chosen])
                label = f"{controller}" + (" + tank" if safety_filter == "tank" else "")
                ax.errorbar(x, y, yerr=ci, fmt=style, marker="o", ms=3, capsize=2,
                            color=cycle[i % len(cycle)], label=label)
        ax.set_xlabel(UNITS[name])
        ax.set_ylabel("final error (m)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, out, dpi=120)


# ----------------------------------------------------------------------------- the study's figures
def fig3(r: Results, out: Path) -> None:
    fig, axes = new_figure(figsize=(6.5, 4))
    ax = axes[0, 0]
    c4 = HEATMAP_CONFIGURATION
    curves = [("baseline (hand-tuned)", r.study.evaluations("hand-tuned", c4))]
    curves += [(f"ours, Stage {k}", r.study.evaluations("ours", c4, k)) for k in STAGES]
    for label, jobs in curves:
        found = r.error_traces(jobs)
        if found is None:
            continue
        time, errors = found
        band(ax, time, errors, f"{label} (n={errors.shape[0]})")
    ax.axhline(0.12, color="grey", ls=":", lw=1, label="success radius 0.12 m")
    ax.set(xlabel="time (s)", ylabel="end-effector error (m)",
           title="Fig. 3: error vs time, 4-6-E (mean, 95 % CI)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out)


def _bars(ax, labels, samples, ylabel, title):
    summaries = [Summary.of(s) for s in samples]
    errs = [x.ci95 if math.isfinite(x.ci95) else 0.0 for x in summaries]
    ax.bar(range(len(labels)), [x.mean for x in summaries], yerr=errs, capsize=4,
           color=colours()[: len(labels)])
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    ax.set(ylabel=ylabel, title=title)
    ax.grid(alpha=0.3, axis="y")


def fig4(r: Results, out: Path) -> None:
    methods = [("hand-tuned", "hand-tuned"), ("best-fixed", "best-fixed"),
               ("ppo", "conventional RL"), ("ours", "ours (Stage 3)")]
    fig, axes = new_figure(1, 2, figsize=(9, 3.8))
    for ax, (key, ylabel) in zip(axes[0], (("final_error_m", "final error (m)"),
                                           ("reach_time_s", "reach time (s)")), strict=True):
        _bars(ax, [n for _, n in methods],
              [r.final(m, HEATMAP_CONFIGURATION, key) for m, _ in methods], ylabel,
              f"Fig. 4: {ylabel.split(' (')[0]}, 4-6-E")
    save_figure(fig, out)


def fig5(r: Results, out: Path) -> None:
    import matplotlib.ticker

    fig, axes = new_figure(2, 3, figsize=(13, 6.5), sharex=True)
    edges = np.linspace(0, r.scale.steps, 21)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for col, configuration in enumerate(CONFIGURATIONS):
        for method, label in (("ppo", "conventional RL"), ("ours", "ours")):
            curves = [c for s in r.scale.seeds
                      if (c := r.learning_curve(method, configuration, s)) is not None]
            if not curves:
                continue
            for row, key in enumerate(("return", "final_error_m")):
                samples = np.array([binned(c["timesteps"], c[key], edges) for c in curves])
                band(axes[row, col], centres, samples, f"{label} (n={len(curves)} seeds)",
                     marker="o", ms=2)
        axes[0, col].set_title(f"Fig. 5: {configuration}")
        axes[0, col].set_ylabel("training episode return")
        axes[1, col].set_ylabel("final error (m)")
        axes[1, col].set_xlabel("environment steps (thousands)")
        axes[1, col].xaxis.set_major_formatter(
            matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}"))
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
        axes[0, col].legend(fontsize=7)
    save_figure(fig, out)


def fig6(r: Results, out: Path) -> None:
    fig, axes = new_figure(1, 3, figsize=(13, 3.8))
    for ax, (key, ylabel) in zip(axes[0], (("final_error_m", "final error (m)"),
                                           ("reach_time_s", "reach time (s)"),
                                           ("peak_force_n", "peak F_rep (N)")), strict=True):
        _bars(ax, [f"ours {c}" for c in CONFIGURATIONS] + [f"ppo {c}" for c in CONFIGURATIONS],
              [r.final("ours", c, key) for c in CONFIGURATIONS]
              + [r.final("ppo", c, key) for c in CONFIGURATIONS],
              ylabel, f"Fig. 6: {ylabel.split(' (')[0]}")
    save_figure(fig, out)


def fig7(heat, retrained, out: Path) -> None:
    maps = [(h, name) for h, name in ((heat, "α, β held"), (retrained, "retrained per cell"))
            if h is not None]
    fig, axes = new_figure(max(len(maps), 1), 3, figsize=(12, 3.6 * max(len(maps), 1)))
    for row, (h, name) in enumerate(maps):
        grid = h.grid
        for col, (key, label) in enumerate((("return", "episode return"),
                                            ("final_error_m", "final error (m)"),
                                            ("peak_force_n", "peak F_rep (N)"))):
            ax = axes[row, col]
            values = h.cells(key)
            image = ax.imshow(values, origin="lower", cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(grid)), [f"{g:g}" for g in grid])
            ax.set_yticks(range(len(grid)), [f"{g:g}" for g in grid])
            ax.set(xlabel="β", ylabel="α", title=f"Fig. 7: {label} ({name})")
            for i in range(len(grid)):
                for j in range(len(grid)):
                    ax.text(j, i, f"{values[i, j]:.3g}", ha="center", va="center", fontsize=7,
                            color="w")
            fig.colorbar(image, ax=ax)
    if not maps:
        axes[0, 0].text(0.5, 0.5, "heatmap job missing", ha="center")
    save_figure(fig, out)


ABLATION = (("ppo", "PPO"), ("lyapunov", "+ Lyapunov"), ("advisor", "+ advisor"),
            ("ours", "+ both"))


def fig8(r: Results, out: Path) -> None:
    fig, axes = new_figure(1, 3, figsize=(13, 3.8))
    for ax, (key, ylabel) in zip(axes[0], (("final_error_m", "final error (m)"),
                                           ("episode_return", "episode return"),
                                           ("peak_force_n", "peak F_rep (N)")), strict=True):
        _bars(ax, [n for _, n in ABLATION],
              [r.final(m, HEATMAP_CONFIGURATION, key) for m, _ in ABLATION], ylabel,
              f"Ablation (4-6-E): {ylabel.split(' (')[0]}")
    save_figure(fig, out)


def fig9(sweeps: dict, out: Path) -> None:
    """Final error, peak F_rep and return against alpha (4-6-E, beta 0.5) under the readings:
    the node reference decides the physics (one line each), the torque term only the return
    (solid: task, dashed: total); ``sweeps``: reading -> SweepResult."""
    from avmc.experiments.sweeps import GAIN_SETS

    fig, axes = new_figure(3, 2, figsize=(11, 9.5), sharex=True)
    cycle = colours()
    references = list(dict.fromkeys(reading_settings(n)["node_reference"] for n in sweeps))
    for col, gain_set in enumerate(GAIN_SETS):
        for reading, sweep in sweeps.items():
            settings = reading_settings(reading)
            colour = cycle[references.index(settings["node_reference"]) % len(cycle)]
            middle = sweep.betas.index(0.5) if 0.5 in sweep.betas else 0
            style = "-" if settings["torque_term"] == "task" else "--"
            rows = [("episode_return", reading)]
            if settings["torque_term"] == "task" or not any(
                    reading_settings(o) == {**settings, "torque_term": "task"} for o in sweeps):
                rows = [("final_error_m", settings["node_reference"]),
                        ("peak_force_n", settings["node_reference"]), *rows]
            for key, label in rows:
                row = ("final_error_m", "peak_force_n", "episode_return").index(key)
                axes[row, col].plot(sweep.alphas, sweep.cells(gain_set, key)[:, middle],
                                    style if key == "episode_return" else "-", marker="o",
                                    ms=3, color=colour, label=label)
        kp, kd = GAIN_SETS[gain_set]
        axes[0, col].set_title(f"Fig. 9: readings, {gain_set} gains (Kp {kp:g}, Kd {kd:g})")
        axes[0, col].set_ylabel("final error (m)")
        axes[1, col].set_ylabel("peak F_rep (N)")
        axes[2, col].set_ylabel("episode return")
        axes[2, col].set_xlabel("α (4-6-E, β = 0.5)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, title="node reference")
    axes[2, 0].legend(fontsize=7, title="reading")
    save_figure(fig, out)


def fig10(samples: dict, configuration: str, out: Path) -> None:
    """Peak F_rep and reach time per text: best-fixed, the shaped optimum, the trained policy
    (``samples`` from experiments/text_behaviour.figure_samples)."""
    fig, axes = new_figure(1, 2, figsize=(9, 3.8))
    width = 0.27
    for ax, (key, ylabel) in zip(axes[0], (("peak_force_n", "peak F_rep (N)"),
                                           ("reach_time_s", "reach time (s)")), strict=True):
        texts = list(samples["ours"][key])
        for i, name in enumerate(("best-fixed", "shaped-optimum", "ours")):
            means, errs = [], []
            for text in texts:
                s = Summary.of(samples[name][key][text])
                means.append(s.mean if s.n else np.nan)
                errs.append(s.ci95 if s.n > 1 and np.isfinite(s.ci95) else 0.0)
            ax.bar(np.arange(len(texts)) + (i - 1) * width, means, width, yerr=errs, capsize=3,
                   color=colours()[i], label=name if name != "ours" else "ours (trained)")
        ax.set_xticks(range(len(texts)), texts)
        ax.set(ylabel=ylabel, title=f"{ylabel.split(' (')[0]} by task text, {configuration}")
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].legend(fontsize=8)
    save_figure(fig, out)


def draw_study_figures(r: Results, text_samples: dict, text_configuration: str,
                       out_dir: Path) -> list[Path]:
    """Figs. 3-10 of a study's REPORT.md into ``out_dir`` (:data:`FIGURES`, in order)."""
    out_dir = Path(out_dir)
    paths = [out_dir / name for name in FIGURES]
    heat, retrained = r.heatmaps()
    fig3(r, paths[0])
    fig4(r, paths[1])
    fig5(r, paths[2])
    fig6(r, paths[3])
    fig7(heat, retrained, paths[4])
    fig8(r, paths[5])
    fig9(r.sweeps(), paths[6])
    fig10(text_samples, text_configuration, paths[7])
    return paths


def plot_simplex_gains(record: dict, out: Path) -> Path:
    """A conditioned policy's mean gains over the priority simplex (from
    ``conditioned_report.simplex_gains``): one ternary panel per gain (Kp_E, Kd_E, alpha)."""
    points = np.asarray(record["points"])  # (n, 3): safety, compliance, efficiency
    names = [n for n in ("Kp_E", "Kd_E", "alpha") if n in record["gains"][0]]
    fig, axes = new_figure(1, len(names), figsize=(4.2 * len(names), 3.8))
    # barycentric -> plane: efficiency at (0, 0), safety at (1, 0), compliance on top
    x = points[:, 0] + 0.5 * points[:, 1]
    y = points[:, 1] * math.sqrt(3) / 2
    for ax, name in zip(axes[0], names, strict=True):
        values = np.array([g[name] for g in record["gains"]])
        drawn = ax.tricontourf(x, y, values, levels=12, cmap="viridis")
        fig.colorbar(drawn, ax=ax, shrink=0.8)
        ax.plot([0, 1, 0.5, 0], [0, 0, math.sqrt(3) / 2, 0], color="black", lw=0.8)
        for label, (px, py), ha in (("efficiency", (0, -0.06), "center"),
                                    ("safety", (1, -0.06), "center"),
                                    ("compliance", (0.5, 0.9), "center")):
            ax.text(px, py, label, ha=ha, fontsize=8)
        ax.set_title(f"mean {name}", pad=16)
        ax.set_axis_off()
        ax.set_aspect("equal")
    return save_figure(fig, out)
