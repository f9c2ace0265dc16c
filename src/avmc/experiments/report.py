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

import math
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avmc.envs.readings import DEFAULT_READING, reading_settings
from avmc.evaluation.records import read_json, read_learning_curve, write_json, write_text
from avmc.evaluation.stats import Summary, bootstrap_iqm, paired, welch
from avmc.experiments.jobs import RunSummary, job_dir
from avmc.experiments.plots import band, binned, colours, new_figure, save_figure
from avmc.experiments.study import (
    CONFIGURATIONS,
    FAMILIES,
    FAMILY_METHODS,
    METHODS,
    STAGES,
    EvalResult,
    Study,
)
from avmc.experiments.sweeps import GAIN_SETS, SweepResult, sweep_table
from avmc.experiments.text_behaviour import fig_text_behaviour, text_section
from avmc.experiments.verdicts import both, compare, minor, slope, threshold

__all__ = ["ABLATION", "both", "Claim", "claims", "compare", "fig3", "fig4", "fig5", "fig6",
           "fig7", "fig8", "FIGURES", "fmt", "learning_curve", "Results", "SECTIONS",
           "seed_level_rows", "slope", "threshold", "write_report"]

FIGURES = ("fig3_error_vs_time.png", "fig4_baseline_vs_ours.png", "fig5_learning_curves.png",
           "fig6_configurations.png", "fig7_heatmaps.png", "fig8_ablation.png",
           "fig9_readings.png", "fig10_text_behaviour.png")
SECTIONS = ("Setup", "Claims", "Readings of the paper", "Adaptation headroom",
            "Stability certificate", "From text to behaviour", "Figures", "Advisor", "Videos",
            "Differences from the paper", "Jobs")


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

    def __init__(self, root: Path, study: Study) -> None:
        self.root, self.study, self.scale = Path(root), study, study.scale

    def per_seed(self, method: str, configuration: str, stage: int | None = None,
                 key: str = "final_error_m") -> list[np.ndarray]:
        """Per-episode values of each evaluation job (one per seed; one for a baseline);
        missing jobs are left out."""
        values = []
        for job in self.study.evaluations(method, configuration, stage):
            result = self.study.result(self.root, job)
            if result is not None:
                values.append(result.values(key))
        return values

    def episodes(self, method: str, configuration: str, stage: int | None = None,
                 key: str = "final_error_m") -> np.ndarray:
        """Pooled per-episode values; empty if the jobs are missing."""
        parts = self.per_seed(method, configuration, stage, key)
        return np.concatenate(parts) if parts else np.array([], dtype=float)

    def final(self, method: str, configuration: str, key: str = "final_error_m") -> np.ndarray:
        """A method's final policy (a refined method's last stage), pooled over seeds."""
        return self.episodes(method, configuration, None, key)


def fmt(x: np.ndarray, unit: str = "", digits: int = 3) -> str:
    return Summary.of(x).text(unit, digits)


# ----------------------------------------------------------------------------- claims
def claims(r: Results, heat) -> list[Claim]:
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
    ours_f, ppo_f = r.final("ours", c4, "peak_force_n"), r.final("ppo", c4, "peak_force_n")
    v, t = compare(ours_f, ppo_f)
    rows.append(Claim("Ours presses the obstacle less than conventional RL (4-6-E, peak F_rep: "
                      "the priority of the study's safety-first task)", "implied (Sec. 3.1)",
                      f"{fmt(ours_f, ' N', 1)} vs {fmt(ppo_f, ' N', 1)}; success "
                      f"{np.nanmean(r.final('ours', c4, 'success')):.2f} vs "
                      f"{np.nanmean(r.final('ppo', c4, 'success')):.2f}", t, v))
    s1 = r.episodes("ours", c4, 1)
    v, t = compare(ours_err, s1)
    rows.append(Claim("Refinement improves the policy from Stage 1 to Stage 3", "Fig. 3",
                      f"{fmt(ours_err, ' m')} vs {fmt(s1, ' m')}", t, v))
    s1_f = r.episodes("ours", c4, 1, "peak_force_n")
    v, t = compare(ours_f, s1_f)
    rows.append(Claim("Refinement lowers peak F_rep from Stage 1 to Stage 3 (the task's "
                      "priority)", "Fig. 3", f"{fmt(ours_f, ' N', 1)} vs {fmt(s1_f, ' N', 1)}",
                      t, v))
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
    lyap_f, adv_f = (r.final(m, c4, "peak_force_n") for m in ("lyapunov", "advisor"))
    v, t = both(compare(ours_f, lyap_f), compare(ours_f, adv_f))
    rows.append(Claim("Complementary benefits on the task's priority: Lyapunov + advisor "
                      "presses less than either alone (4-6-E peak F_rep)", "implied",
                      f"both {fmt(ours_f, ' N', 1)}, Lyapunov only {fmt(lyap_f, ' N', 1)}, "
                      f"advisor only {fmt(adv_f, ' N', 1)}", t, v))
    if heat is not None:
        grid = heat.grid
        for key, positive, text in (
            ("final_error_m", True, "Small α favours accuracy (final error grows with α)"),
            ("return", False, "Small α favours reward (return falls with α)"),
            ("peak_force_n", False, "Large α favours safety (F_rep falls with α)"),
        ):
            values = heat.cells(key)
            v, t = slope(grid, values, positive)
            rows.append(Claim(text, "Fig. 7", f"α = 0: {np.nanmean(values[0]):.3g}, α = 1: "
                              f"{np.nanmean(values[-1]):.3g} (mean over β)", t, v))
        v, t = minor(heat.cells("final_error_m"))
        rows.append(Claim("β matters less than α (final error)", "β minor", t + " m",
                          "descriptive: ranges of the marginal means", v))
    return rows


# ----------------------------------------------------------------------------- figures
def _traces(r: Results, jobs) -> tuple[np.ndarray, np.ndarray] | None:
    errors, time = [], None
    for job in jobs:
        path = job_dir(r.root, job.id) / "traces.npz"
        if path.exists():
            data = np.load(path)
            errors.append(data["error_m"])
            time = data["time_s"][0]
    if not errors:
        return None
    return time, np.concatenate(errors)


def fig3(r: Results, out: Path) -> None:
    fig, axes = new_figure(figsize=(6.5, 4))
    ax = axes[0, 0]
    curves = [("baseline (hand-tuned)", r.study.evaluations("hand-tuned", "4-6-E"))]
    curves += [(f"ours, Stage {k}", r.study.evaluations("ours", "4-6-E", k)) for k in STAGES]
    for label, jobs in curves:
        found = _traces(r, jobs)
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
        _bars(ax, [n for _, n in methods], [r.final(m, "4-6-E", key) for m, _ in methods],
              ylabel, f"Fig. 4: {ylabel.split(' (')[0]}, 4-6-E")
    save_figure(fig, out)


def learning_curve(r: Results, method: str, configuration: str, seed: int):
    """A training job's learning curve; a refined job's stages joined, steps continued."""
    base = job_dir(r.root, r.study.train(method, configuration, seed).id)
    if not METHODS[method][1]:
        return read_learning_curve(base / "run")
    parts, offset = [], 0
    for stage in STAGES:
        folder = base / "refine" / f"stage-{stage}"
        part = read_learning_curve(folder)
        if part is not None:
            part["timesteps"] = part["timesteps"] + offset
            parts.append(part)
        if (folder / "status.json").exists():
            offset += read_json(folder / "status.json", "run status")["num_timesteps"]
    if not parts:
        return None
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def fig5(r: Results, out: Path) -> None:
    import matplotlib.ticker

    fig, axes = new_figure(2, 3, figsize=(13, 6.5), sharex=True)
    edges = np.linspace(0, r.scale.steps, 21)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for col, configuration in enumerate(CONFIGURATIONS):
        for method, label in (("ppo", "conventional RL"), ("ours", "ours")):
            curves = [c for s in r.scale.seeds
                      if (c := learning_curve(r, method, configuration, s)) is not None]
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
        _bars(ax, [n for _, n in ABLATION], [r.final(m, "4-6-E", key) for m, _ in ABLATION],
              ylabel, f"Ablation (4-6-E): {ylabel.split(' (')[0]}")
    save_figure(fig, out)


def fig9(sweeps: dict[str, SweepResult], out: Path) -> None:
    """Final error, peak F_rep and return against alpha (4-6-E, beta 0.5) under the readings:
    the node reference decides the physics (one line each), the torque term only the return
    (solid: task, dashed: total)."""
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


# ----------------------------------------------------------------------------- readings
def trained_mechanism(r: Results, heat) -> list[str]:
    """The trained study's verdict on each of MECHANISM_CLAIMS (its own reading)."""
    c4, e = "4-6-E", "E"
    err = {c: r.final("ours", c) for c in CONFIGURATIONS}
    force = {c: r.final("ours", c, "peak_force_n") for c in CONFIGURATIONS}
    verdicts = [
        both(compare(err[e], err["6-E"]), compare(err[e], err[c4]))[0],
        both(compare(force[e], force["6-E"], False), compare(force[e], force[c4], False))[0],
        compare(force[c4], force[e])[0],
        compare(r.final("ours", c4, "reach_time_s"), r.final("ours", e, "reach_time_s"))[0],
    ]
    if heat is None:
        return verdicts + ["–"] * 4
    for key, positive in (("final_error_m", True), ("return", False), ("peak_force_n", False)):
        verdicts.append(slope(heat.grid, heat.cells(key), positive)[0])
    verdicts.append(minor(heat.cells("final_error_m"))[0])
    return verdicts


def readings_section(study: Study, sweeps: dict[str, SweepResult], trained: list[str]
                     ) -> list[str]:
    """The mechanism claims under every reading (fixed gains) beside the trained study's."""
    chosen = study.settings.reading
    lines = ["## Readings of the paper", "",
             "The paper's text leaves open where links 4 and 6 are pulled (eq. 1) and which "
             "torque eq. 9 charges; `envs/readings.py` names the readings, docs/design-choices.md "
             f"says why `{DEFAULT_READING}` is the default. This study ran under `{chosen}`. "
             "Each cell judges one of the paper's mechanism claims from fixed-gain sweeps "
             "(experiments/sweeps.py, `avmc sweep`: the same constant gains on every node, "
             f"held-out scenarios, {study.scale.heatmap_episodes} episodes per cell). The last "
             "column is the trained study's own verdict (ours; the 4-6-E heatmap).", ""]
    lines += sweep_table(sweeps, chosen, trained)
    return lines


# ----------------------------------------------------------------------------- headroom
def headroom_section(r: Results) -> list[str]:
    """Best constant gains, each gain law, and the learned policies, per task family."""
    study, root = r.study, r.root
    lines = ["## Adaptation headroom", "",
             "How much can adapting the gains gain at all? Each gain law (experiments/"
             "schedules.py) is tuned like best-fixed (CMA-ES, "
             f"{study.scale.schedule_trials} trials × {study.scale.schedule_episodes_per_trial} "
             "training scenarios; `constant` *is* best-fixed, tuned here for the family) and "
             "evaluated on the held-out scenarios; the learned policies start at the "
             "family's constant gains. `paper` is the paper's task (its learned rows are the "
             "study's own 4-6-E policies); `fragile` is ours: each obstacle's cost of being "
             "pressed (the λ_F scale) log-uniform in 0.01–100 and shown to the policy, so that "
             "the best gains differ from episode to episode. Return: mean ± 95 % CI over "
             "episodes. Against the family's constant gains: a law paired episode by episode "
             "(the same held-out scenarios), a learned policy by Welch (pooled over seeds). "
             "The share of the headroom a learned policy claims is given only where the best "
             "law's gain is significant.", ""]
    for name, family in FAMILIES.items():
        constant_job = study.schedule(name, "constant")
        constant = study.result(root, constant_job)
        if constant is None:
            continue
        base = constant.values("episode_return")
        lines += [f"**{name}** ({family.configuration})", "",
                  "| controller | return | final error (m) | peak F_rep (N) | vs constant |",
                  "|---|---|---|---|---|"]
        best_law, best_mean, best_p = "constant", float(np.nanmean(base)), math.nan
        rows = [(f"law `{law}`", study.result(root, study.schedule(name, law)))
                for law in family.laws]
        seed_means = {}  # learned label -> each seed's mean held-out return
        for method in FAMILY_METHODS:
            parts = [study.result(root, job) for job in study.family_evaluations(name, method)]
            parts = [x for x in parts if x is not None]
            if parts:
                rows.append((f"learned `{method}`", _pooled(parts)))
                seed_means[f"learned `{method}`"] = [
                    float(np.nanmean(x.values("episode_return"))) for x in parts]
        for label, result in rows:
            if result is None:
                continue
            ret = result.values("episode_return")
            is_law = label.startswith("law") and len(ret) == len(base)
            test, p_value = ("paired", paired(ret, base)[1]) if is_law else (
                "Welch", welch(ret, base)[1])
            if label == "law `constant`":
                versus = "–"
            elif is_law and np.array_equal(ret, base):  # its tuning kept the constant gains
                versus = "+0.00: the constant gains (tuning found nothing better)"
            else:
                versus = (f"{np.nanmean(ret) - np.nanmean(base):+.2f}, "
                          f"{test} p = {p_value:.3g}")
            lines.append(f"| {label} | {fmt(ret, '', 2)} | "
                         f"{fmt(result.values('final_error_m'), '', 3)} | "
                         f"{fmt(result.values('peak_force_n'), '', 1)} | {versus} |")
            if label.startswith("law") and np.nanmean(ret) > best_mean:
                best_law, best_mean, best_p = label, float(np.nanmean(ret)), p_value
        gap = best_mean - float(np.nanmean(base))
        learned = {lbl: res for lbl, res in rows if lbl.startswith("learned") and res}
        if gap <= 0:
            verdict = "no law beats the constant gains: nothing to adapt on these scenarios"
        elif not best_p < 0.05:
            verdict = (f"best: {best_law}, {gap:+.2f} over the constant gains, not significant "
                       f"(p = {best_p:.3g}): no headroom measured at this scale")
        else:
            verdict = f"best: {best_law}, {gap:+.2f} over the constant gains (p = {best_p:.3g})"
            for label, result in learned.items():
                ret = result.values("episode_return")
                closed = (float(np.nanmean(ret)) - best_mean + gap) / gap
                verdict += (f"; {label.removeprefix('learned ')} claims {closed:.0%} of it "
                            f"(its own gain: Welch p = {welch(ret, base)[1]:.3g}")
                means = np.asarray(seed_means.get(label, []))
                if means.size > 1:  # the seed as the unit: t over seed means vs the constant's
                    above = int(np.sum(means > np.nanmean(base)))
                    p_seed = paired(means, np.full(means.size, np.nanmean(base)))[1]
                    verdict += (f"; seed level: {above} of {means.size} seeds above the "
                                f"constant's mean, t-test over seed means p = {p_seed:.3g}")
                verdict += ")"
        lines += ["", verdict + ".", ""]
    return lines


def _pooled(results: list) -> EvalResult:
    keys = results[0].episodes.keys()
    return EvalResult(summary={}, episodes={k: [v for x in results for v in x.episodes[k]]
                                           for k in keys})


def certificate_section(r: Results) -> list[str]:
    """The certificate checks beside the paper's stability claim."""
    lines = ["## Stability certificate", "",
             "The paper: \"Lyapunov-based RL enforces theoretical stability constraints\". "
             "Checked (rl/certificate.py, `avmc certify`) on fresh held-out rollouts and on "
             "sampled workspace states, inside the stated region (outside a 2 cm ball around "
             "the goal, not where an obstacle blocks the way): the learned critic against eq. 7, "
             "the closed loop's stored energy V (kinetic + virtual springs + obstacle springs) "
             "against non-increase at the step's gains, and the strict energy V + eps dU/dt "
             "against a strict decrease; *along* charges the gain change between steps too.", "",
             "| policy | candidate | rollouts | workspace | along (rollouts) "
             "| region share (rollouts, workspace) | mean / max violation | counterexamples |",
             "|---|---|---|---|---|---|---|---|"]
    for job in r.study.certifications():
        result = r.study.result(r.root, job)
        if result is None:
            continue
        for name, c in result.candidates.items():
            along = c.get("rollout_rate_along")  # None (NaN in JSON) for the learned critic
            along = "–" if along is None or math.isnan(along) else f"{along:.3f}"
            lines.append(f"| `{job.train}` | {name} | {c['rollout_rate']:.3f} | "
                         f"{c['workspace_rate']:.3f} | {along} | "
                         f"{result.rollout_region_share:.2f}, "
                         f"{result.workspace_region_share:.2f} | {c['mean_violation']:.3g} / "
                         f"{c['max_violation']:.3g} | {len(c['counterexamples'])} |")
        lines.append(f"| | figure | [certificate.png](jobs/{job.id}/certificate.png) "
                     "| | | | | |")
    return lines


# ----------------------------------------------------------------------------- seed level
def seed_level_rows(r: Results) -> list[str]:
    """IQM over seeds of each method's per-seed mean, with 95 % stratified-bootstrap CIs."""
    lines = ["| method | configuration | seeds | final error IQM (m) [95 % CI] | "
             "return IQM [95 % CI] |", "|---|---|---|---|---|"]
    rows = [(m, c) for m in ("ppo", "ours") for c in CONFIGURATIONS]
    rows += [(m, "4-6-E") for m in ("lyapunov", "advisor")]
    for method, configuration in rows:
        cells = []
        n = 0
        for key, digits in (("final_error_m", 3), ("episode_return", 1)):
            scores = [float(np.nanmean(v)) for v in r.per_seed(method, configuration, None, key)
                      if np.isfinite(v).any()]
            n = len(scores)
            point, low, high = bootstrap_iqm([np.array(scores)])
            cells.append("missing" if not scores else
                         f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]")
        lines.append(f"| {method} | {configuration} | {n} | {cells[0]} | {cells[1]} |")
    return lines


# ----------------------------------------------------------------------------- the report
def write_report(root: Path, study: Study, summary: RunSummary, wall_s: float,
                 total_wall_s: float | None = None) -> Path:
    root, scale, llm = Path(root), study.scale, study.settings.llm
    figures = root / "figures"
    r = Results(root, study)
    heat = study.result(root, study.heatmap())
    retrained_job = study.heatmap(retrained=True)
    retrained = study.result(root, retrained_job) if retrained_job is not None else None
    fig3(r, figures / FIGURES[0])
    fig4(r, figures / FIGURES[1])
    fig5(r, figures / FIGURES[2])
    fig6(r, figures / FIGURES[3])
    fig7(heat, retrained, figures / FIGURES[4])
    fig8(r, figures / FIGURES[5])
    sweeps = {job.reading: result for job in study.sweeps()
              if (result := study.result(root, job)) is not None}
    fig9(sweeps, figures / FIGURES[6])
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
              f"* Reading of the paper's text: `{study.settings.reading}` "
              f"({_reading_text(study.settings.reading)}; docs/design-choices.md); the "
              "mechanism claims under every reading are in \"Readings of the paper\".",
              f"* Advisor: `{llm}`; heatmap grid α, β ∈ {list(scale.heatmap_grid)}, "
              f"{scale.heatmap_episodes} episodes per cell"
              + ("; also retrained per cell." if scale.retrain_heatmap else "."),
              f"* Machine: {platform.machine()}, {platform.system()}, Python "
              f"{platform.python_version()}; wall time {wall_s / 60:.1f} min"
              + (f" ({total_wall_s / 60:.1f} min with the earlier invocations)."
                 if total_wall_s is not None and total_wall_s > wall_s + 1.0 else "."), ""]
    lines += ["## Claims", "",
              "Mean ± 95 % CI (Student t) over seeds × episodes; tests as in "
              "`avmc.experiments.report`.", "",
              "| claim | paper | ours | test | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c.claim} | {c.paper} | {c.ours} | {c.test} | **{c.verdict}** |" for c in rows]
    lines += ["", "### Seed level", "",
              "Episodes of one seed share a policy, so the pooled intervals above treat them as "
              "more independent than they are. Here each seed is one score (its mean over the "
              "held-out episodes): the interquartile mean over seeds with a 95 % stratified-"
              "bootstrap interval (2000 resamples of the seeds), as rliable reports it. With "
              "few seeds the interval is wide; that is the honest width.", ""]
    lines += seed_level_rows(r)
    lines += [""] + readings_section(study, sweeps, trained_mechanism(r, heat))
    lines += [""] + headroom_section(r)
    lines += [""] + certificate_section(r)
    fig_text_behaviour(root, study, figures / FIGURES[7])
    lines += [""] + text_section(root, study, f"figures/{FIGURES[7]}")
    lines += ["", "## Figures", ""]
    lines += [f"![{name}](figures/{name})" for name in FIGURES]
    lines += ["", "## Advisor", ""]
    for method, configuration in study.runs:
        if not METHODS[method][1]:
            continue
        for seed in scale.seeds:
            job = study.train(method, configuration, seed)
            result = study.result(root, job)
            if result is None or not result.advisor:
                continue
            stages = "; ".join(_stage_text(a) for a in result.advisor)
            lines.append(f"* `{job.id}` ({result.advisor[0]['backend']}): {stages}")
    lines += ["", "Full transcripts: `jobs/train/<method>/<configuration>/seed-N/refine/llm/`.",
              "", "## Videos", ""]
    for job in study.videos():
        video = study.result(root, job)
        if video is not None:
            lines.append(f"* [{job.name}](jobs/{job.id}/episode.mp4) — final error "
                         f"{video.final_error_m:.3f} m")
    lines += ["", "## Differences from the paper", "",
              "* MuJoCo instead of Webots; our own Panda MJCF (Franka DH, published inertias).",
              "* Compliant obstacles as explicit penalty springs; our scenario distribution.",
              f"* The reading `{study.settings.reading}` of eqs. 1 and 9 "
              "(docs/design-choices.md, where the literal reading is one flag away).",
              "* Lyapunov PPO is our definition (the paper publishes none): critic on the cost-"
              "to-go, descent violation, dual ascent, GAE of the violation (docs/training.md).",
              f"* Advisor `{llm}`" + (" (rules + sentence encoder) instead of GPT-4o."
                                      if llm == "offline" else "."),
              f"* Scale `{scale.name}`: {len(scale.seeds)} seeds × {scale.steps} steps "
              "(the paper: 5 × 300 000).", "",
              "## Jobs", "",
              f"{len(summary.done)} run now, {len(summary.skipped)} already finished, "
              f"{len(summary.failed)} failed, {len(summary.blocked)} blocked by a failure."]
    for job_id in summary.rerun:
        lines.append(f"* rerun `{job_id}` (its earlier result was stale or not valid)")
    for job_id in summary.failed:
        error = read_json(job_dir(root, job_id) / "error.json", "job error")["error"]
        lines.append(f"* failed `{job_id}`: {error}")
    for job_id in summary.blocked:
        lines.append(f"* blocked `{job_id}`")
    path = write_text(root / "REPORT.md", "\n".join(lines) + "\n")
    write_json(root / "claims.json", [c.__dict__ for c in rows])
    return path


def _reading_text(name: str) -> str:
    settings = reading_settings(name)
    where = {"shared": "every node pulled to the target (eq. 1 as written)",
             "posture": "links 4 and 6 sprung to their start positions, E to the target",
             "ik": "links 4 and 6 sprung to an IK solution that reaches the target"}
    torque = {"total": "eq. 9 charges τ of eq. 4, gravity torque included",
              "task": "eq. 9 charges τ_task of eq. 3"}
    return f"{where[settings['node_reference']]}; {torque[settings['torque_term']]}"


def _stage_text(call: dict) -> str:
    weights = ", ".join(f"{k} {call['weights'][k]:.3f}" for k in call["labels"]) or "none"
    fallback = " — fell back to offline" if call["fallback"] else ""
    return f"stage {call['stage']}: λ {weights}{fallback}"
