"""A finished (or partly finished) study's results, read by the study's own jobs.

:class:`Results` answers "the per-episode values of method M on configuration C" by asking the
:class:`~avmc.experiments.study.Study` for the jobs and reading their ``result.json``; it also
reads the traces and learning curves the figures draw. Nothing here tests or formats.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avmc.experiments.jobs import job_dir
from avmc.experiments.spec import METHODS, STAGES, EvalResult
from avmc.rl.run import learning_curve, stage_folder

__all__ = ["Results", "pooled"]


class Results:
    """Per-episode values of every evaluation job of a study, pooled over seeds."""

    def __init__(self, root: Path, study) -> None:
        self.root, self.study, self.scale = Path(root), study, study.scale

    def result(self, job):
        """The validated result of ``job``, or None if it has not finished."""
        return self.study.result(self.root, job)

    def per_seed(self, method: str, configuration: str, stage: int | None = None,
                 key: str = "final_error_m") -> list[np.ndarray]:
        """Per-episode values of each evaluation job (one per seed; one for a baseline);
        missing jobs are left out."""
        values = []
        for job in self.study.evaluations(method, configuration, stage):
            result = self.result(job)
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

    def seed_iqm(self, method: str, configuration: str, key: str
                 ) -> tuple[int, float, float, float]:
        """(seeds, IQM over seeds of each seed's mean, its 95 % stratified-bootstrap CI) of a
        method's final policy."""
        from avmc.evaluation.stats import bootstrap_iqm

        scores = [float(np.nanmean(v)) for v in self.per_seed(method, configuration, None, key)
                  if np.isfinite(v).any()]
        return (len(scores), *bootstrap_iqm([np.array(scores)]))

    def heatmaps(self) -> tuple:
        """(held, retrained) heatmap results; None where missing or not in the scale."""
        held = self.result(self.study.heatmap())
        retrained_job = self.study.heatmap(retrained=True)
        return held, self.result(retrained_job) if retrained_job is not None else None

    def sweeps(self) -> dict:
        """reading -> SweepResult of the finished sweeps."""
        return {job.reading: result for job in self.study.sweeps()
                if (result := self.result(job)) is not None}

    def error_traces(self, jobs) -> tuple[np.ndarray, np.ndarray] | None:
        """(time [s], error [m] episodes x steps) of evaluation jobs' traces, pooled; None if
        none is there."""
        errors, time = [], None
        for job in jobs:
            path = job_dir(self.root, job.id) / "traces.npz"
            if path.exists():
                data = np.load(path)
                errors.append(data["error_m"])
                time = data["time_s"][0]
        if not errors:
            return None
        return time, np.concatenate(errors)

    def learning_curve(self, method: str, configuration: str, seed: int):
        """A training job's learning curve; a refined job's stages joined, steps continued."""
        base = job_dir(self.root, self.study.train(method, configuration, seed).id)
        if not METHODS[method][1]:
            return learning_curve(base / "run")
        return learning_curve(stage_folder(base / "refine", STAGES[-1]))


def pooled(results: list) -> EvalResult:
    """Several evaluation results as one (their episodes joined)."""
    keys = results[0].episodes.keys()
    return EvalResult(summary={}, episodes={k: [v for x in results for v in x.episodes[k]]
                                           for k in keys})
