"""The feedback summary the advisor reads after a stage (Eureka's format).

Each metric is given as its values at checkpoints through the stage, then max / mean / min, e.g.
``final_error_m: [0.21, 0.15, 0.09], max 0.21, mean 0.15, min 0.09``; then the held-out
evaluation of the stage's final policy, including how often each label's predicate held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avmc.envs.observation import ObservationLayout
from avmc.evaluation.evaluate import Evaluation
from avmc.evaluation.records import read_learning_curve
from avmc.llm.guidance import LABELS, Guidance
from avmc.llm.shaping import predicates

__all__ = ["curve_checkpoints", "CURVE_METRICS", "evaluation_feedback", "EVALUATION_METRICS",
           "Feedback", "N_CHECKPOINTS"]

CURVE_METRICS = ("return", "final_error_m", "reach_time_s", "peak_force_n")
EVALUATION_METRICS = ("final_error_m", "reach_time_s", "success_rate", "peak_force_n",
                      "oscillation_count", "overshoot_m", "return")
N_CHECKPOINTS = 8


@dataclass(frozen=True)
class Feedback:
    """What one stage produced: training curves at checkpoints and a held-out evaluation."""

    stage: int
    curves: dict[str, list[float]]  # metric -> values at checkpoints
    evaluation: dict[str, float]  # held-out means, incl. kp_e_mean and rate_<label>
    previous: Guidance | None = None
    notes: list[str] = field(default_factory=list)

    def text(self) -> str:
        lines = []
        for name, values in self.curves.items():
            finite = [v for v in values if math.isfinite(v)]
            shown = ", ".join(_fmt(v) for v in values)
            stats = (f", max {_fmt(max(finite))}, mean {_fmt(float(np.mean(finite)))}, "
                     f"min {_fmt(min(finite))}") if finite else ""
            lines.append(f"training {name}: [{shown}]{stats}")
        for name, value in self.evaluation.items():
            lines.append(f"held-out {name}: {_fmt(value)}")
        lines.extend(self.notes)
        return "\n".join(lines)


def _fmt(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.4g}"


def curve_checkpoints(run_dir: Path, n: int = N_CHECKPOINTS) -> dict[str, list[float]]:
    """Means of the learning-curve metrics over ``n`` equal chunks of the stage's episodes
    (``run_dir``: a training run folder with curve.csv)."""
    curve = read_learning_curve(run_dir)
    curves: dict[str, list[float]] = {}
    if curve is None:
        return curves
    rows = curve["episode"].size
    chunks = np.array_split(np.arange(rows), min(n, rows))
    for name in CURVE_METRICS:
        values = curve[name]
        curves[name] = [float(np.nanmean(values[c])) if np.isfinite(values[c]).any()
                        else math.nan for c in chunks]
    return curves


def evaluation_feedback(evaluation: Evaluation, guidance: Guidance, n_nodes: int
                        ) -> dict[str, float]:
    """Held-out means, the mean end-effector stiffness and each predicate's rate of steps."""
    summary = evaluation.summary.to_dict()
    out = {name: summary[name]["mean"] for name in EVALUATION_METRICS}
    counts = dict.fromkeys(LABELS, 0)
    total, kp_e = 0, []
    layout = ObservationLayout(n_nodes)
    velocity = layout.velocity(layout.end_effector)
    for trace in evaluation.traces:
        steps = np.isfinite(trace.error_m).sum()
        kp = trace.gains[:steps, n_nodes - 1]
        speed = np.linalg.norm(trace.observations[1 : steps + 1, velocity], axis=1)
        kp_e.extend(kp.tolist())
        for t in range(steps):
            fired = predicates(kp[t], speed[t], trace.error_m[t], trace.force_rep_n[t],
                               trace.time_s[t], guidance.thresholds)
            for label in LABELS:
                counts[label] += fired[label]
        total += steps
    out["kp_e_mean_n_per_m"] = float(np.mean(kp_e)) if kp_e else math.nan
    for label in LABELS:
        out[f"rate_{label}"] = counts[label] / max(total, 1)
    return out
