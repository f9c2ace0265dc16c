"""The report's "From text to behaviour" section: does the task text reach the arm?

For each text of :data:`avmc.experiments.study.TEXTS` (one scene, one priority each): the
Guidance the advisor reads from it, eq. 9's best constant gains beside the text's shaped optimum
(:mod:`avmc.experiments.optimum`), and the policies refined under it (``ours``, the study's
seeds), all on the same held-out episodes. The verdicts ask what the texts ask, at the seed
level as well as pooled:

* the safety text presses the obstacle at most 0.6 x as hard as the efficiency text;
* the efficiency text reaches the target in at most 0.8 x the safety text's time;
* each text's policy reaches its own optimum: its mean shaped return (eq. 11, under Stage 1's
  Guidance) is within the shaped optimum's 95 % interval or above it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from avmc.evaluation.stats import Summary
from avmc.experiments.spec import HEATMAP_CONFIGURATION, TEXT_CONFIGURATION, TEXTS
from avmc.experiments.verdicts import compare

if TYPE_CHECKING:
    from avmc.experiments.study import Study

__all__ = ["FORCE_RATIO", "REACH_RATIO", "figure_samples", "text_section"]

FORCE_RATIO = 0.6  # safety text's peak F_rep <= this x the efficiency text's
REACH_RATIO = 0.8  # efficiency text's reach time <= this x the safety text's


def _text_results(root: Path, study: Study) -> dict[str, list]:
    """Each text's held-out evaluations of its final policies, one per seed (missing left out)."""
    results = {}
    for text in TEXTS:
        found = (study.result(root, study.text_evaluation(text, seed))
                 for seed in study.scale.seeds)
        results[text] = [r for r in found if r is not None]
    return results


def _values(results: list, key: str) -> list[np.ndarray]:
    """Per-seed values of ``key`` from evaluations (those that hold it)."""
    return [r.values(key) for r in results if key in r.episodes]


def _pooled(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.array([], dtype=float)


def _cell(x: np.ndarray, digits: int) -> str:
    s = Summary.of(np.asarray(x, dtype=float))
    return "–" if s.n == 0 else s.text(digits=digits)


def _seed_means(parts: list[np.ndarray]) -> list[float]:
    return [float(np.nanmean(p)) for p in parts if np.isfinite(p).any()]


def _ratio_verdict(a: list[np.ndarray], b: list[np.ndarray], ratio: float) -> tuple[str, str]:
    """Verdict for "a's mean <= ratio x b's mean", pooled (Welch on a vs ratio x b) and by seed
    (each seed of a, paired with the same seed of b, below ratio x it)."""
    pa, pb = _pooled(a), _pooled(b)
    if not len(pa) or not len(pb):
        return "missing", "no results"
    verdict, test = compare(pa, ratio * pb)
    ma, mb = _seed_means(a), _seed_means(b)
    ok = sum(x <= ratio * y for x, y in zip(ma, mb, strict=False))
    n = min(len(ma), len(mb))
    if verdict == "reproduced" and ok < n:
        verdict = "inconclusive"
    ours = (f"{np.nanmean(pa):.3g} vs {np.nanmean(pb):.3g} (ratio "
            f"{np.nanmean(pa) / np.nanmean(pb):.2f})")
    return verdict, f"{ours}; {test} against {ratio:g} ×; seeds {ok}/{n}"


def _optimum_rows(label: str, optimum) -> list[str]:
    """Table rows of an OptimumJob's best-fixed and shaped optimum."""
    rows = []
    for name in ("best-fixed", "shaped-optimum"):
        c = optimum.controllers[name]
        e = {k: np.array([np.nan if v is None else v for v in vals], dtype=float)
             for k, vals in c["episodes"].items()}
        rows.append(f"| {label} | {name} | {c['gains']['Kp_E']:.0f} | "
                    f"{_cell(e['peak_force_n'], 1)} | {_cell(e['reach_time_s'], 3)} | "
                    f"{_cell(e['final_error_m'], 4)} | {_cell(e['success'], 2)} | "
                    f"{_cell(np.array(c['shaped_return']), 2)} |")
    return rows


def task_rows(root: Path, study: Study) -> list[str]:
    """The study's own task: its shaped optimum on the heatmap configuration beside the
    trained methods' final policies (no shaped return for those: the study does not score it)."""
    optimum = study.result(root, study.optimum("task"))
    if optimum is None:
        return ["The study's own task: its shaped-optimum job is missing."]
    g = optimum.guidance
    lines = [f"The study's own task on {HEATMAP_CONFIGURATION} (λ unsafe "
             f"{g['weights']['unsafe']:.3f}, F* {g['thresholds']['force_n']:.1f} N): how far "
             "its text moves the best constant gains, and where the trained policies ended.", "",
             "| task | controller | Kp_E (N/m) | peak F_rep (N) | reach time (s) | final error "
             "(m) | success | shaped return |", "|---|---|---|---|---|---|---|---|"]
    lines += _optimum_rows("study task", optimum)
    for method in ("ours", "ppo"):
        parts = {k: [] for k in ("peak_force_n", "reach_time_s", "final_error_m", "success")}
        for job in study.evaluations(method, HEATMAP_CONFIGURATION):
            result = study.result(root, job)
            if result is not None:
                for k in parts:
                    parts[k].append(result.values(k))
        v = {k: _pooled(p) for k, p in parts.items()}
        lines.append(f"| study task | {method} (final, {len(parts['success'])} seeds) | – | "
                     f"{_cell(v['peak_force_n'], 1)} | {_cell(v['reach_time_s'], 3)} | "
                     f"{_cell(v['final_error_m'], 4)} | {_cell(v['success'], 2)} | – |")
    return lines


def text_section(root: Path, study: Study, figure: str) -> list[str]:
    """The markdown lines of the section (``figure``: the figure's path under the study)."""
    root = Path(root)
    evaluations = _text_results(root, study)
    lines = ["## From text to behaviour", ""] + task_rows(root, study) + ["",
             f"One scene (the paper's), one text per priority; `ours` refined under each on "
             f"{TEXT_CONFIGURATION} with the study's seeds and budget, Stage 1 starting at the "
             "text's shaped optimum (the best constant gains under its R^LLM, eq. 11). Held-out "
             "episodes; the shaped return is scored under Stage 1's Guidance of each text.", ""]
    optima = {t: study.result(root, study.optimum(t)) for t in TEXTS}
    lines += ["| text | priorities (safety / compliance / efficiency) | λ unsafe / rigid / "
              "inefficient | F* (N) | t* (s) |", "|---|---|---|---|---|"]
    for text, optimum in optima.items():
        if optimum is None:
            lines.append(f"| {text} | missing | | | |")
            continue
        g = optimum.guidance
        p = g.get("priorities") or {}
        lines.append(f"| {text}: “{TEXTS[text]}” | "
                     + " / ".join(f"{p.get(k, float('nan')):.2f}"
                                  for k in ("safety", "compliance", "efficiency"))
                     + " | " + " / ".join(f"{g['weights'][k]:.3f}"
                                          for k in ("unsafe", "rigid", "inefficient"))
                     + f" | {g['thresholds']['force_n']:.1f} | {g['thresholds']['time_s']:.2f} |")
    lines += ["", "| text | controller | Kp_E (N/m) | peak F_rep (N) | reach time (s) | final "
              "error (m) | success | shaped return |", "|---|---|---|---|---|---|---|---|"]
    for text, optimum in optima.items():
        if optimum is None:
            continue
        lines += _optimum_rows(text, optimum)
        v = {k: _pooled(_values(evaluations[text], k)) for k in
             ("kp_e_mean_n_per_m", "peak_force_n", "reach_time_s", "final_error_m", "success",
              "shaped_return")}
        n = len(evaluations[text])
        seeds = f"{n} seed{'s' if n != 1 else ''}"
        lines.append(f"| {text} | ours ({seeds}) | {_cell(v['kp_e_mean_n_per_m'], 0)} | "
                     f"{_cell(v['peak_force_n'], 1)} | {_cell(v['reach_time_s'], 3)} | "
                     f"{_cell(v['final_error_m'], 4)} | {_cell(v['success'], 2)} | "
                     f"{_cell(v['shaped_return'], 2)} |")
    lines += ["", "| claim | ours | verdict |", "|---|---|---|"]
    force = [_values(evaluations[t], "peak_force_n") for t in ("safety", "efficiency")]
    verdict, text = _ratio_verdict(*force, FORCE_RATIO)
    lines.append(f"| The safety text presses at most {FORCE_RATIO:g} × as hard as the "
                 f"efficiency text (peak F_rep) | {text} | **{verdict}** |")
    reach = [_values(evaluations[t], "reach_time_s") for t in ("efficiency", "safety")]
    verdict, text = _ratio_verdict(*reach, REACH_RATIO)
    lines.append(f"| The efficiency text reaches in at most {REACH_RATIO:g} × the safety "
                 f"text's time | {text} | **{verdict}** |")
    for text_name, optimum in optima.items():
        parts = _values(evaluations[text_name], "shaped_return")
        if optimum is None or not parts:
            continue
        s = Summary.of(np.array(optimum.controllers["shaped-optimum"]["shaped_return"]))
        means = _seed_means(parts)
        ok = sum(m >= s.mean - s.ci95 for m in means)
        pooled = float(np.nanmean(_pooled(parts)))
        verdict = ("reproduced" if pooled >= s.mean - s.ci95 and ok == len(means)
                   else "not reproduced")
        lines.append(f"| The {text_name} text's policy reaches its shaped optimum (shaped return "
                     f"≥ the optimum's 95 % interval) | {pooled:.2f} vs {s.text(digits=2)}; seeds "
                     f"{ok}/{len(means)} | **{verdict}** |")
    lines += ["", f"![text to behaviour]({figure})"]
    return lines


def figure_samples(root: Path, study: Study) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Per-episode values the text figure draws: ``[controller][metric][text]`` for
    best-fixed, the shaped optimum and the trained policy (pooled over seeds)."""
    evaluations = _text_results(root, study)
    optima = {t: study.result(root, study.optimum(t)) for t in TEXTS}
    samples: dict = {}
    for name in ("best-fixed", "shaped-optimum", "ours"):
        samples[name] = {}
        for key in ("peak_force_n", "reach_time_s"):
            samples[name][key] = {}
            for text in TEXTS:
                if name == "ours":
                    x = _pooled(_values(evaluations[text], key))
                else:
                    optimum = optima[text]
                    vals = [] if optimum is None else optimum.controllers[name]["episodes"][key]
                    x = np.array([np.nan if v is None else v for v in vals], dtype=float)
                samples[name][key][text] = x
    return samples
