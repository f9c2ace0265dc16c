"""``avmc reproduce``: run (or continue) a study's jobs into one folder and write its report."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from avmc.errors import InputError, require_extras
from avmc.evaluation.manifest import manifest
from avmc.evaluation.records import folder_lock, prepare_output_dir, write_json
from avmc.experiments.jobs import check_ray_address, run_jobs
from avmc.experiments.report import write_family_report, write_report
from avmc.experiments.study import Study

__all__ = ["reproduce"]


def _earlier_wall_time_s(path: Path) -> float:
    """The wall time of the invocations before this one (0 for a new or unreadable record): a
    resumed or rerun study reports the time of all of them."""
    try:
        record = json.loads(path.read_text())
        return float(record.get("wall_time_total_s", record["manifest"]["wall_time_s"]))
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0


def reproduce(out: Path, study: Study, executor: str = "local", workers: int = 2,
              ray_address: str | None = None, log=print, only_family: str | None = None
              ) -> Path:
    """Run (or continue) the whole study into ``out`` and write its REPORT.md; with
    ``only_family``, only that task family's jobs, and a REPORT.md of its sections."""
    require_extras("rl", "llm", "tune", "plot", "video", *(("ray",) if executor == "ray" else ()))
    if executor == "ray" and ray_address:
        check_ray_address(ray_address)  # in seconds, before any folder is made
    if study.settings.llm == "openai":
        from avmc.llm.advisors import require_api_key

        require_api_key(study.settings.llm_base_url)  # before any job starts
    created = not Path(out).exists()
    out = prepare_output_dir(Path(out), "study folder")
    try:
        return _reproduce_locked(out, study, executor, workers, ray_address, log, only_family)
    except InputError:  # refused before any job ran (a Ray "auto" with no cluster, ...)
        if created and {p.name for p in out.iterdir()} <= {".lock"}:
            shutil.rmtree(out)  # leaves no empty study folder behind
        raise


def _reproduce_locked(out: Path, study: Study, executor: str, workers: int,
                      ray_address: str | None, log, only_family: str | None) -> Path:
    with folder_lock(out, "study folder"):  # one study at a time in a folder
        earlier_s = _earlier_wall_time_s(out / "study.json")
        start = time.perf_counter()
        jobs = study.jobs() if only_family is None else study.family_jobs(only_family)
        summary = run_jobs(jobs, out, executor, workers, ray_address, log=log)
        wall = time.perf_counter() - start
        write_json(out / "study.json", {
            "scale": study.scale.__dict__, "settings": study.settings.__dict__,
            "executor": executor, "jobs": summary.__dict__, "manifest": manifest(None, wall),
            "wall_time_total_s": earlier_s + wall, "only_family": only_family})
        where = ("a local pool of " + str(workers) if executor == "local"
                 else "Ray" + (f" at {ray_address}" if ray_address else " (started here)"))
        report = (write_report(out, study, summary, wall, earlier_s + wall, where)
                  if only_family is None else
                  write_family_report(out, study, summary, wall, only_family,
                                      earlier_s + wall))
    log(f"{len(summary.done)} jobs run, {len(summary.skipped)} skipped, "
        f"{len(summary.failed)} failed in {wall / 60:.1f} min -> {report}")
    return report
