"""REPORT.md and the figures of a study: each paper claim beside our number, with a verdict.

Verdicts, per claim, on per-episode values pooled over seeds (n seeds x n episodes):

* comparisons (A better than B): Welch's t-test, two-sided, alpha = 0.05. "reproduced" if the
  difference is significant in the claimed direction; "not reproduced" if the point estimate goes
  the other way (significantly or not); "inconclusive" if it goes the claimed way but not
  significantly;
* thresholds (F_rep above 80 N): "reproduced" if the 95 % CI lies above, "not reproduced" if below,
  else "inconclusive";
* heatmap trends: the slope of the cell means against alpha (least squares over the grid), with
  its p-value, judged like a comparison.
"""

from __future__ import annotations

import csv
import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from avmc.experiments.jobs import job_dir, result_of  # noqa: E402
from avmc.experiments.plots import binned, mean_and_ci  # noqa: E402
from avmc.experiments.study import (  # noqa: E402
    CONFIGURATIONS,
    HEATMAP_CONFIGURATION,
    Scale,
    train_id,
)

FIGURES = ("fig3_error_vs_time.png", "fig4_baseline_vs_ours.png", "fig5_learning_curves.png",
           "fig6_configurations.png", "fig7_heatmaps.png", "fig8_ablation.png")
SECTIONS = ("Setup", "Claims", "Figures", "Advisor", "Videos", "Differences from the paper",
            "Jobs")


@dataclass(frozen=True)
class Claim:
    claim: str
    paper: str
    ours: str
    test: str
    verdict: str


# ----------------------------------------------------------------------------- loading
class Results:
    """Per-episode values of every evaluation job of a study, pooled over seeds."""

    def __init__(self, root: Path, scale: Scale) -> None:
        self.root, self.scale = Path(root), scale

    def episodes(self, method: str, configuration: str, stage: int | None = None,
                 key: str = "final_error_m") -> np.ndarray:
        """Pooled per-episode values; empty if the jobs are missing."""
        if method in ("hand-tuned", "best-fixed"):
            ids = [f"eval/{method}/{configuration}"]
        else:
            suffix = f"/stage-{stage}" if stage else ""
            ids = [f"eval/{method}/{configuration}/seed-{s}{suffix}" for s in self.scale.seeds]
        values = []
        for job_id in ids:
            result = result_of(self.root, job_id)
            if result is not None:
                values.extend(result["episodes"][key])
        return np.array(values, dtype=float)

    def final(self, method: str, configuration: str, key: str = "final_error_m") -> np.ndarray:
        stage = 3 if method in ("ours", "advisor") else None
        return self.episodes(method, configuration, stage, key)


def mean_ci(x: np.ndarray) -> tuple[float, float, int]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, 0
    if x.size == 1:
        return float(x[0]), math.nan, 1
    half = stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half), int(x.size)


def fmt(x: np.ndarray, unit: str = "", digits: int = 3) -> str:
    m, h, n = mean_ci(x)
    if n == 0:
        return "missing"
    ci = f" ± {h:.{digits}f}" if math.isfinite(h) else ""
    return f"{m:.{digits}f}{ci}{unit} (n={n})"


def compare(a: np.ndarray, b: np.ndarray, lower_is_claimed: bool = True) -> tuple[str, str]:
    """Verdict and test text for "a is lower than b" (or higher)."""
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size < 2 or b.size < 2:
        return "inconclusive", "too few values"
    t, p = stats.ttest_ind(a, b, equal_var=False)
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
    m, h, n = mean_ci(x)
    if n < 2:
        return "inconclusive", "too few values"
    low, high = m - h, m + h
    text = f"95 % CI [{low:.1f}, {high:.1f}] vs {level:g}"
    if (low > level) if above else (high < level):
        return "reproduced", text
    if (high < level) if above else (low > level):
        return "not reproduced", text
    return "inconclusive", text


def slope(grid: list[float], values: np.ndarray, axis: int, positive: bool) -> tuple[str, str]:
    """Least-squares slope of cell means against alpha (axis 0) or beta (axis 1)."""
    g = np.asarray(grid)
    x = np.repeat(g, len(g)) if axis == 0 else np.tile(g, len(g))
    y = np.asarray(values).ravel()
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return "inconclusive", "too few cells"
    fit = stats.linregress(x[ok], y[ok])
    text = f"slope {fit.slope:.3g} per unit, p = {fit.pvalue:.3g}"
    claimed = fit.slope > 0 if positive else fit.slope < 0
    if not claimed:
        return "not reproduced", text
    return ("reproduced" if fit.pvalue < 0.05 else "inconclusive"), text


# ----------------------------------------------------------------------------- claims
def claims(r: Results, heat: dict | None) -> list[Claim]:
    c4 = "4-6-E"
    rows = []
    ours_err, base_err = r.final("ours", c4), r.final("hand-tuned", c4)
    v, t = compare(ours_err, base_err)
    rows.append(Claim("Ours (Stage 3) has a lower final error than the VMC baseline (4-6-E)",
                      "0.0762 vs 0.0858 m", f"{fmt(ours_err, ' m')} vs {fmt(base_err, ' m')}",
                      t, v))
    ours_t = r.final("ours", c4, "reach_time_s")
    base_t = r.final("hand-tuned", c4, "reach_time_s")
    v, t = compare(ours_t, base_t)
    rows.append(Claim("Ours reaches the target faster than the baseline", "0.150 vs 0.429 s",
                      f"{fmt(ours_t, ' s')} vs {fmt(base_t, ' s')}", t, v))
    ppo_err = r.final("ppo", c4)
    v, t = compare(ours_err, ppo_err)
    rows.append(Claim("Ours has a lower final error than conventional RL (4-6-E)",
                      "lower (Fig. 5)", f"{fmt(ours_err, ' m')} vs {fmt(ppo_err, ' m')}", t, v))
    s1 = r.episodes("ours", c4, 1)
    v, t = compare(ours_err, s1)
    rows.append(Claim("Refinement improves the policy from Stage 1 to Stage 3", "Fig. 3",
                      f"{fmt(ours_err, ' m')} vs {fmt(s1, ' m')}", t, v))
    e_err = r.final("ours", "E")
    v, t = both(compare(e_err, r.final("ours", "6-E")), compare(e_err, r.final("ours", c4)))
    rows.append(Claim("E has the lowest final error of the three configurations", "lowest",
                      f"E {fmt(e_err, ' m')}, 6-E {fmt(r.final('ours', '6-E'), ' m')}, "
                      f"4-6-E {fmt(ours_err, ' m')}", t, v))
    e_force = r.final("ours", "E", "peak_force_n")
    v, t = threshold(e_force, 80.0)
    rows.append(Claim("E presses the obstacle with more than 80 N", "> 80 N",
                      fmt(e_force, " N", 1), t, v))
    e_t, f_t = r.final("ours", "E", "reach_time_s"), r.final("ours", c4, "reach_time_s")
    v, t = compare(f_t, e_t)
    rows.append(Claim("4-6-E reaches faster than E", "0.108 vs 0.200 s",
                      f"{fmt(f_t, ' s')} vs {fmt(e_t, ' s')}", t, v))
    f_force = r.final("ours", c4, "peak_force_n")
    v, t = compare(f_force, e_force)
    rows.append(Claim("4-6-E presses the obstacle less than E", "22.6 N vs > 80 N",
                      f"{fmt(f_force, ' N', 1)} vs {fmt(e_force, ' N', 1)}", t, v))
    v, t = both(compare(ours_err, r.final("lyapunov", c4)),
                compare(ours_err, r.final("advisor", c4)))
    rows.append(Claim("Complementary benefits: Lyapunov + advisor beats either alone (4-6-E "
                      "final error)", "implied",
                      f"both {fmt(ours_err, ' m')}, Lyapunov only "
                      f"{fmt(r.final('lyapunov', c4), ' m')}, advisor only "
                      f"{fmt(r.final('advisor', c4), ' m')}", t, v))
    if heat is not None:
        grid = heat["grid"]
        for key, positive, text in (
            ("final_error_m", True, "Small α favours accuracy (final error grows with α)"),
            ("return", False, "Small α favours reward (return falls with α)"),
            ("peak_force_n", False, "Large α favours safety (F_rep falls with α)"),
        ):
            v, t = slope(grid, np.array(heat[key]), 0, positive)
            values = np.array(heat[key])
            rows.append(Claim(text, "Fig. 7", f"α = 0: {np.nanmean(values[0]):.3g}, α = 1: "
                              f"{np.nanmean(values[-1]):.3g} (mean over β)", t, v))
        err = np.array(heat["final_error_m"])
        range_alpha = float(np.nanmax(np.nanmean(err, 1)) - np.nanmin(np.nanmean(err, 1)))
        range_beta = float(np.nanmax(np.nanmean(err, 0)) - np.nanmin(np.nanmean(err, 0)))
        rows.append(Claim("β matters less than α (final error)", "β minor",
                          f"range over β {range_beta:.3f} m vs over α {range_alpha:.3f} m",
                          "descriptive: ranges of the marginal means",
                          "reproduced" if range_beta < range_alpha else "not reproduced"))
    return rows


# ----------------------------------------------------------------------------- figures
def _traces(root: Path, job_ids: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    errors, time = [], None
    for job_id in job_ids:
        path = job_dir(root, job_id) / "traces.npz"
        if path.exists():
            data = np.load(path)
            errors.append(data["error_m"])
            time = data["time_s"][0]
    if not errors:
        return None
    return time, np.concatenate(errors)


def fig3(r: Results, out: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4))
    seeds = r.scale.seeds
    curves = [("baseline (hand-tuned)", ["eval/hand-tuned/4-6-E"])]
    curves += [(f"ours, Stage {k}", [f"eval/ours/4-6-E/seed-{s}/stage-{k}" for s in seeds])
               for k in (1, 2, 3)]
    for label, ids in curves:
        found = _traces(r.root, ids)
        if found is None:
            continue
        time, errors = found
        mean, half = mean_and_ci(errors)
        line, = ax.plot(time, mean, label=f"{label} (n={errors.shape[0]})")
        ax.fill_between(time, mean - half, mean + half, color=line.get_color(), alpha=0.2)
    ax.axhline(0.12, color="grey", ls=":", lw=1, label="success radius 0.12 m")
    ax.set(xlabel="time (s)", ylabel="end-effector error (m)",
           title="Fig. 3: error vs time, 4-6-E (mean, 95 % CI)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, out)


def _bars(ax, labels, samples, ylabel, title):
    stats_ = [mean_ci(s) for s in samples]
    means = [m for m, _, _ in stats_]
    errs = [h if math.isfinite(h) else 0.0 for _, h, _ in stats_]
    ax.bar(range(len(labels)), means, yerr=errs, capsize=4,
           color=plt.rcParams["axes.prop_cycle"].by_key()["color"][: len(labels)])
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    ax.set(ylabel=ylabel, title=title)
    ax.grid(alpha=0.3, axis="y")


def fig4(r: Results, out: Path) -> None:
    methods = [("hand-tuned", "hand-tuned"), ("best-fixed", "best-fixed"),
               ("ppo", "conventional RL"), ("ours", "ours (Stage 3)")]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, (key, ylabel) in zip(axes, (("final_error_m", "final error (m)"),
                                        ("reach_time_s", "reach time (s)")), strict=True):
        _bars(ax, [n for _, n in methods], [r.final(m, "4-6-E", key) for m, _ in methods],
              ylabel, f"Fig. 4: {ylabel.split(' (')[0]}, 4-6-E")
    _save(fig, out)


def _curve(folder: Path, offset: int) -> dict[str, np.ndarray] | None:
    path = folder / "curve.csv"
    if not path.exists():
        return None
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    data = {k: np.array([float(x[k]) for x in rows]) for k in ("timesteps", "return",
                                                                 "final_error_m")}
    data["timesteps"] = data["timesteps"] + offset
    return data


def learning_curve(root: Path, method: str, configuration: str, seed: int):
    base = job_dir(root, train_id(method, configuration, seed))
    if (base / "refine").exists():
        parts, offset = [], 0
        for stage in (1, 2, 3):
            part = _curve(base / "refine" / f"stage-{stage}", offset)
            status = base / "refine" / f"stage-{stage}" / "status.json"
            if part is not None:
                parts.append(part)
            if status.exists():
                offset += json.loads(status.read_text())["num_timesteps"]
        if not parts:
            return None
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _curve(base / "run", 0)


def fig5(r: Results, out: Path) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    edges = np.linspace(0, r.scale.steps, 21)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for col, configuration in enumerate(CONFIGURATIONS):
        for method, label in (("ppo", "conventional RL"), ("ours", "ours")):
            curves = [c for s in r.scale.seeds
                      if (c := learning_curve(r.root, method, configuration, s)) is not None]
            if not curves:
                continue
            for row, key in enumerate(("return", "final_error_m")):
                samples = np.array([binned(c["timesteps"], c[key], edges) for c in curves])
                mean, half = mean_and_ci(samples)
                ok = np.isfinite(mean)
                ax = axes[row, col]
                line, = ax.plot(centres[ok], mean[ok], marker="o", ms=2,
                                label=f"{label} (n={len(curves)} seeds)")
                ax.fill_between(centres[ok], (mean - half)[ok], (mean + half)[ok],
                                color=line.get_color(), alpha=0.2)
        axes[0, col].set_title(f"Fig. 5: {configuration}")
        axes[0, col].set_ylabel("training episode return")
        axes[1, col].set_ylabel("final error (m)")
        axes[1, col].set_xlabel("environment steps (thousands)")
        axes[1, col].xaxis.set_major_formatter(
            matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}"))
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
        axes[0, col].legend(fontsize=7)
    _save(fig, out)


def fig6(r: Results, out: Path) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, ylabel) in zip(axes, (("final_error_m", "final error (m)"),
                                        ("reach_time_s", "reach time (s)"),
                                        ("peak_force_n", "peak F_rep (N)")), strict=True):
        _bars(ax, [f"ours {c}" for c in CONFIGURATIONS] + [f"ppo {c}" for c in CONFIGURATIONS],
              [r.final("ours", c, key) for c in CONFIGURATIONS]
              + [r.final("ppo", c, key) for c in CONFIGURATIONS],
              ylabel, f"Fig. 6: {ylabel.split(' (')[0]}")
    _save(fig, out)


def fig7(heat: dict | None, retrained: dict | None, out: Path) -> None:
    maps = [(h, name) for h, name in ((heat, "α, β held"), (retrained, "retrained per cell"))
            if h is not None]
    fig, axes = plt.subplots(max(len(maps), 1), 3, figsize=(12, 3.6 * max(len(maps), 1)),
                             squeeze=False)
    for row, (h, name) in enumerate(maps):
        grid = h["grid"]
        for col, (key, label) in enumerate((("return", "episode return"),
                                            ("final_error_m", "final error (m)"),
                                            ("peak_force_n", "peak F_rep (N)"))):
            ax = axes[row, col]
            values = np.array(h[key])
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
    _save(fig, out)


def fig8(r: Results, out: Path) -> None:
    methods = [("ppo", "PPO"), ("lyapunov", "+ Lyapunov"), ("advisor", "+ advisor"),
               ("ours", "+ both")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, ylabel) in zip(axes, (("final_error_m", "final error (m)"),
                                        ("episode_return", "episode return"),
                                        ("peak_force_n", "peak F_rep (N)")), strict=True):
        _bars(ax, [n for _, n in methods], [r.final(m, "4-6-E", key) for m, _ in methods],
              ylabel, f"Ablation (4-6-E): {ylabel.split(' (')[0]}")
    _save(fig, out)


def _save(fig, out: Path) -> None:
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- the report
def write_report(root: Path, scale: Scale, summary: dict, wall_s: float, llm: str) -> Path:
    root = Path(root)
    figures = root / "figures"
    r = Results(root, scale)
    heat = result_of(root, "heatmap/held")
    retrained = result_of(root, "heatmap/retrained")
    fig3(r, figures / FIGURES[0])
    fig4(r, figures / FIGURES[1])
    fig5(r, figures / FIGURES[2])
    fig6(r, figures / FIGURES[3])
    fig7(heat, retrained, figures / FIGURES[4])
    fig8(r, figures / FIGURES[5])
    rows = claims(r, heat)
    lines = [f"# avmc study — scale `{scale.name}`", ""]
    lines += ["## Setup", "",
              f"* Seeds {list(scale.seeds)}; {scale.steps} environment steps per training run "
              f"(refined runs: 3 stages sharing them); rollout {scale.rollout_steps}, "
              f"{scale.n_envs} envs; PPO settings of the paper otherwise (docs/training.md).",
              f"* Held-out evaluation: {scale.eval_episodes} episodes per policy (baselines: "
              f"{scale.eval_episodes * len(scale.seeds)}), eval stream seed 0; the advisor's "
              "feedback uses another stream.",
              "* Scenarios: target and start pose randomised, one compliant sphere 0–10 cm back "
              "along the approach line and 2–6 cm off it, radius 4–6 cm, stiffness 300–5000 N/m "
              "(log-uniform).",
              "* Gains: Kp 20–1500 N/m, Kd 2–120 N s/m (log-uniform in the action), α, β in "
              "[0, 1]; torque limits: the paper's.",
              f"* Advisor: `{llm}`; heatmap grid α, β ∈ {list(scale.heatmap_grid)}, "
              f"{scale.heatmap_episodes} episodes per cell"
              + ("; also retrained per cell." if scale.retrain_heatmap else "."),
              f"* Machine: {platform.machine()}, {platform.system()}, Python "
              f"{platform.python_version()}; wall time {wall_s / 60:.1f} min.", ""]
    lines += ["## Claims", "",
              "Mean ± 95 % CI (Student t) over seeds × episodes; tests as in "
              "`avmc.experiments.report`.", "",
              "| claim | paper | ours | test | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c.claim} | {c.paper} | {c.ours} | {c.test} | **{c.verdict}** |" for c in rows]
    lines += ["", "## Figures", ""]
    lines += [f"![{name}](figures/{name})" for name in FIGURES]
    lines += ["", "## Advisor", ""]
    for job_id in sorted(p for p in _train_ids(scale) if "/ours/" in p or "/advisor/" in p):
        result = result_of(root, job_id)
        if result is None or "advisor" not in result:
            continue
        stages = "; ".join(_stage_text(a) for a in result["advisor"])
        lines.append(f"* `{job_id}` ({result['advisor'][0]['backend']}): {stages}")
    lines += ["", "Full transcripts: `jobs/train/<method>/<configuration>/seed-N/refine/llm/`.",
              "", "## Videos", ""]
    for name in ("hand-tuned-4-6-E", "ours-4-6-E", "ours-E"):
        video = result_of(root, f"video/{name}")
        if video is not None:
            lines.append(f"* [{name}](jobs/video/{name}/episode.mp4) — final error "
                         f"{video['final_error_m']:.3f} m")
    lines += ["", "## Differences from the paper", "",
              "* MuJoCo instead of Webots; our own Panda MJCF (Franka DH, published inertias).",
              "* Compliant obstacles as explicit penalty springs; our scenario distribution.",
              "* Lyapunov PPO is our definition (the paper publishes none): critic on the cost-"
              "to-go, descent violation, dual ascent, GAE of the violation (docs/training.md).",
              f"* Advisor `{llm}`" + (" (rules + sentence encoder) instead of GPT-4o."
                                      if llm == "offline" else "."),
              f"* Scale `{scale.name}`: {len(scale.seeds)} seeds × {scale.steps} steps "
              "(the paper: 5 × 300 000).", "",
              "## Jobs", "",
              f"{len(summary['done'])} run now, {len(summary['skipped'])} already finished, "
              f"{len(summary['failed'])} failed, {len(summary['blocked'])} blocked by a failure."]
    for job_id in summary["failed"]:
        error = json.loads((job_dir(root, job_id) / "error.json").read_text())["error"]
        lines.append(f"* failed `{job_id}`: {error}")
    for job_id in summary["blocked"]:
        lines.append(f"* blocked `{job_id}`")
    path = root / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    (root / "claims.json").write_text(json.dumps([c.__dict__ for c in rows], indent=2))
    return path


def _stage_text(call: dict) -> str:
    weights = ", ".join(f"{k} {call['weights'][k]:.3f}" for k in call["labels"]) or "none"
    fallback = " — fell back to offline" if call["fallback"] else ""
    return f"stage {call['stage']}: λ {weights}{fallback}"


def _train_ids(scale: Scale) -> list[str]:
    ids = [train_id(m, c, s) for m in ("ppo", "ours") for c in CONFIGURATIONS
           for s in scale.seeds]
    return ids + [train_id(m, HEATMAP_CONFIGURATION, s) for m in ("lyapunov", "advisor")
                  for s in scale.seeds]
