"""Independent jobs with deterministic ids, run by a local process pool or by Ray.

A job is data (kind, params, the ids it needs); :func:`run_job` executes one in whatever process
it lands in and writes ``<root>/jobs/<id>/result.json`` when it finishes, or ``error.json`` when
it raises. :func:`run_jobs` runs a job graph in waves (a job starts once what it needs has
finished); finished jobs are skipped, so rerunning a study redoes only what is missing, and a
failed job only stops the jobs that need it.
"""

from __future__ import annotations

import json
import math
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from importlib import import_module
from multiprocessing import get_context
from pathlib import Path
from typing import Any

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class Job:
    id: str  # deterministic, path-like: "train/ours/4-6-E/seed-0"
    kind: str  # "module:function" that takes (params, job_dir) and returns a JSON-able dict
    params: dict = field(default_factory=dict)
    after: tuple[str, ...] = ()


def job_dir(root: Path, job_id: str) -> Path:
    return Path(root) / "jobs" / job_id


def result_of(root: Path, job_id: str) -> dict | None:
    path = job_dir(root, job_id) / "result.json"
    return json.loads(path.read_text()) if path.exists() else None


def run_job(job: Job, root: str) -> dict:
    """Run one job (in any process); returns {"id", "ok", "result" or "error", "wall_s"}."""
    folder = job_dir(Path(root), job.id)
    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    try:
        import torch

        torch.set_num_threads(1)  # one job per core
        module, function = job.kind.split(":")
        result = getattr(import_module(module), function)(job.params, folder)
    except Exception as err:  # noqa: BLE001 - a failed job is reported, the others go on
        record = {"id": job.id, "error": f"{type(err).__name__}: {err}",
                  "traceback": traceback.format_exc()}
        (folder / "error.json").write_text(json.dumps(record, indent=2))
        return {"id": job.id, "ok": False, "error": record["error"],
                "wall_s": time.perf_counter() - start}
    wall = time.perf_counter() - start
    (folder / "error.json").unlink(missing_ok=True)
    (folder / "result.json").write_text(json.dumps({**result, "wall_s": wall}, indent=2,
                                                   allow_nan=True))
    return {"id": job.id, "ok": True, "result": result, "wall_s": wall}


def run_jobs(jobs: list[Job], root: Path, executor: str = "local", workers: int = 2,
             ray_address: str | None = None, log: Callable[[str], Any] = print) -> dict:
    """Run what is not finished yet; returns {"done", "failed", "skipped", "blocked"} id lists."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; allowed: {', '.join(EXECUTORS)}")
    ids = [j.id for j in jobs]
    if len(set(ids)) != len(ids):
        raise ValueError("job ids must be unique")
    root = Path(root)
    finished = {j.id for j in jobs if result_of(root, j.id) is not None}
    summary = {"done": [], "failed": [], "skipped": sorted(finished), "blocked": []}
    if finished:
        log(f"{len(finished)} of {len(jobs)} jobs already finished: skipped")
    done, failed = set(finished), set()
    submit = _ray_submitter(ray_address, workers) if executor == "ray" else None
    pool = (ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
            if executor == "local" else None)
    try:
        while True:
            ready = [j for j in jobs if j.id not in done | failed
                     and all(a in done for a in j.after)]
            if not ready:
                break
            log(f"running {len(ready)} jobs ({executor}): "
                f"{', '.join(j.id for j in ready[:4])}{' ...' if len(ready) > 4 else ''}")
            if pool is not None:
                outcomes, pool = _run_in_pool(pool, ready, str(root), workers)
            else:
                outcomes = submit(ready, str(root))
            for outcome in outcomes:
                if outcome["ok"]:
                    done.add(outcome["id"])
                    summary["done"].append(outcome["id"])
                else:
                    failed.add(outcome["id"])
                    summary["failed"].append(outcome["id"])
                    log(f"job {outcome['id']} failed: {outcome['error']}")
    finally:
        if pool is not None:
            pool.shutdown()
    summary["blocked"] = [j.id for j in jobs if j.id not in done | failed]
    return summary


def _run_in_pool(pool: ProcessPoolExecutor, ready: list[Job], root: str, workers: int):
    """Outcomes of ``ready``; a worker that dies (not just raises) fails only its own job, and
    the pool is replaced for the next wave."""
    futures = [pool.submit(run_job, job, root) for job in ready]
    outcomes, broken = [], False
    for job, future in zip(ready, futures, strict=True):
        try:
            outcomes.append(future.result())
        except BrokenProcessPool as err:
            broken = True
            outcomes.append({"id": job.id, "ok": False, "error": f"worker died: {err}",
                             "wall_s": math.nan})
    if broken:
        pool.shutdown()
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    return outcomes, pool


def _ray_submitter(address: str | None, workers: int):
    import ray

    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=0)(run_job)

    def submit(ready: list[Job], root: str) -> list[dict]:
        return ray.get([remote.remote(job, root) for job in ready])

    return submit
