"""Study jobs: typed specs with ids and identities, run by a local process pool or by Ray.

A job is a frozen dataclass (:class:`Job` subclass): its fields are everything that decides its
result, ``id`` is where it lives (``<root>/jobs/<id>/``) and ``needs`` names the jobs whose
results it reads. Its **identity** is a hash of its kind, its fields and its dependencies'
identities, so a job whose settings (or whose inputs' settings) changed is never mistaken for
a finished one:

* ``job.json`` holds the identity; ``result.json`` (written atomically, validated when read) the
  result. A job is finished when both are there, the identity matches and the result is valid;
  a stale folder (other settings) or a corrupt result is named in the log, cleared and rerun.
* :func:`run_jobs` keeps at most ``workers`` jobs running and starts the next one as soon as
  what it needs has finished; a failed job (``error.json``) only blocks the jobs that need it.
* SIGINT or SIGTERM stop the whole study promptly: nothing new starts, running jobs are
  terminated, finished results stay; a rerun resumes (training jobs from their checkpoints).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field, fields
from multiprocessing import get_context
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, ValidationError

from avmc.errors import InputError, missing_extra
from avmc.evaluation.records import differences, read_json, to_json, write_json

__all__ = ["EXECUTORS", "ExecutorLost", "Job", "RunSummary", "StudyInterrupted",
           "check_ray_address", "job_dir", "job_identity", "read_result", "run_jobs"]

EXECUTORS = ("local", "ray", "inline")
# Bumped when what a job writes changes meaning: every older result is then stale.
JOB_FORMAT = 2
BROKEN_POOL_RETRIES = 1  # a job that was running when a worker died is retried once


class StudyInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the study; finished jobs are kept, a rerun resumes."""


class ExecutorLost(Exception):
    """The executor's cluster stopped answering (a Ray head killed): no job can run on."""


@dataclass(frozen=True)
class Job:
    """A unit of the study. Subclasses are frozen dataclasses whose fields decide the result.

    ``kind`` names the subclass, ``id`` is a path under ``<root>/jobs/``, ``needs`` the ids of
    the jobs whose results it reads, ``Result`` the pydantic model of ``result.json``.
    """

    kind: ClassVar[str] = "job"
    Result: ClassVar[type[BaseModel] | None] = None

    @property
    def id(self) -> str:  # pragma: no cover - every kind defines its own
        raise NotImplementedError

    @property
    def needs(self) -> tuple[str, ...]:
        return ()

    def run(self, folder: Path, root: Path) -> BaseModel | dict:  # pragma: no cover
        raise NotImplementedError

    def folder(self, root: Path) -> Path:
        """Where the job writes (``<root>/jobs/<id>`` unless a kind says otherwise)."""
        return job_dir(root, self.id)

    def missing(self, root: Path) -> str | None:
        """What a finished job's folder lacks that the jobs after it read (None: nothing)."""
        return None

    def spec(self) -> dict:
        """The fields that decide the result, as JSON-able data."""
        return json.loads(to_json({f.name: getattr(self, f.name) for f in fields(self)}))


def job_dir(root: Path, job_id: str) -> Path:
    return Path(root) / "jobs" / job_id


def job_identity(job: Job, needed: dict[str, str]) -> str:
    """Hash of the job's kind, its fields and the identities of the jobs it needs."""
    blob = json.dumps({"format": JOB_FORMAT, "kind": job.kind, "spec": job.spec(),
                       "needs": {i: needed[i] for i in sorted(job.needs)}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def read_result(root: Path, job: Job) -> Any:
    """The validated result of a finished job (its ``Result`` model), or None if missing."""
    path = job.folder(Path(root)) / "result.json"
    if not path.exists():
        return None
    record = read_json(path, "job result")
    if job.Result is None:
        return record
    return job.Result.model_validate(record)


# ----------------------------------------------------------------------------- one job
def run_job(job: Job, root: str, identity: str) -> dict:
    """Run one job (in any process); returns {"id", "ok", "error", "wall_s"}."""
    folder = job.folder(Path(root))
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "job.json", {"id": job.id, "kind": job.kind, "identity": identity,
                                     "spec": job.spec(), "needs": list(job.needs)})
    start = time.perf_counter()
    try:
        result = job.run(folder, Path(root))
    except Exception as err:  # noqa: BLE001 - a failed job is reported, the others go on
        extra = missing_extra(err) if isinstance(err, ImportError) else None
        record = {"id": job.id, "error": extra or f"{type(err).__name__}: {err}",
                  "traceback": traceback.format_exc()}
        write_json(folder / "error.json", record)
        return {"id": job.id, "ok": False, "error": record["error"],
                "wall_s": time.perf_counter() - start}
    wall = time.perf_counter() - start
    (folder / "error.json").unlink(missing_ok=True)
    record = result.model_dump(mode="json") if isinstance(result, BaseModel) else result
    write_json(folder / "result.json", {**record, "wall_s": wall})
    return {"id": job.id, "ok": True, "error": None, "wall_s": wall}


def _one_core() -> None:
    """One torch thread per worker: one job per core (nothing to set without torch: a job
    that needs it then fails with the extra's name)."""
    try:
        from avmc.rl.policy import set_torch_threads
    except ImportError:
        return
    set_torch_threads(1)


def _die_with_parent() -> None:
    """Linux: the kernel kills this process when the one that started it dies (a SIGKILLed
    study leaves no worker behind); elsewhere a thread watches the parent's pid."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # PR_SET_PDEATHSIG
            if os.getppid() != parent:  # the parent died before the call
                os._exit(1)
            return
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="avmc-parent-watch").start()


def _worker_init() -> None:
    """A pool worker leaves Ctrl-C to the main process (which stops it), dies with it, and
    uses one core."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    _one_core()


# ----------------------------------------------------------------------------- the graph
@dataclass
class RunSummary:
    done: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    rerun: list[str] = field(default_factory=list)  # stale or corrupt results, run again
    lost: str | None = None  # why the executor stopped (its cluster gone), or None


def _identities(jobs: list[Job]) -> dict[str, str]:
    by_id = {j.id: j for j in jobs}
    identities: dict[str, str] = {}

    def visit(job: Job, path: tuple[str, ...]) -> str:
        if job.id in identities:
            return identities[job.id]
        if job.id in path:
            raise ValueError(f"job graph has a cycle through {job.id}")
        for need in job.needs:
            if need not in by_id:
                raise ValueError(f"job {job.id} needs {need}, which is not in the study")
            visit(by_id[need], (*path, job.id))
        identities[job.id] = job_identity(job, identities)
        return identities[job.id]

    for job in jobs:
        visit(job, ())
    return identities


def _check_finished(root: Path, job: Job, identity: str, log) -> bool | None:
    """True if finished with this identity; False if never finished; None if a stale or
    corrupt result was found and cleared (the job runs again)."""
    folder = job.folder(root)
    if not (folder / "result.json").exists():
        return _check_unfinished(folder, job, identity, log)
    try:
        stored = read_json(folder / "job.json", "job record")
        if stored.get("identity") != identity:
            changed = differences(stored.get("spec", {}), job.spec()) or ["its inputs"]
            log(f"jobs/{job.id} was made with other settings ({'; '.join(changed[:3])}): "
                f"cleared, it runs again")
            shutil.rmtree(folder)
            return None
        read_result(root, job)
        if (lacking := job.missing(root)) is not None:
            log(f"jobs/{job.id} finished but {lacking}: cleared, it runs again")
            shutil.rmtree(folder)
            return None
    except (InputError, ValidationError, TypeError, AttributeError) as err:
        reason = str(err).splitlines()[0][:160]
        log(f"jobs/{job.id}/result.json is not a valid result ({reason}): discarded, the job "
            f"runs again")
        (folder / "result.json").unlink(missing_ok=True)
        return None
    return True


def _check_unfinished(folder: Path, job: Job, identity: str, log) -> bool | None:
    """An interrupted job resumes only with the settings it was started with: a folder made
    with other settings (or with an unreadable job.json) is cleared (None); else False."""
    if not (folder / "job.json").exists():
        return False
    try:
        stored = read_json(folder / "job.json", "job record")
        same = isinstance(stored, dict) and stored.get("identity") == identity
    except InputError:
        stored, same = {}, False
    if same:
        return False
    spec = stored.get("spec", {}) if isinstance(stored, dict) else {}
    changed = differences(spec, job.spec()) if isinstance(spec, dict) else []
    log(f"jobs/{job.id} holds an unfinished job made with other settings "
        f"({'; '.join((changed or ['its inputs'])[:3])}): cleared, it starts again")
    shutil.rmtree(folder)
    return None


@contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise StudyInterrupted in the main thread while the study runs."""
    def handler(signum, frame):
        raise StudyInterrupted(signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_jobs(jobs: list[Job], root: Path, executor: str = "local", workers: int = 2,
             ray_address: str | None = None, log: Callable[[str], Any] = print,
             skip_finished: bool = True) -> RunSummary:
    """Run what is not finished yet (see the module docstring); returns what happened.

    ``executor``: ``local`` (a pool of ``workers`` spawned processes), ``ray``, or ``inline``
    (one job after the other in this process). ``skip_finished=False`` runs every job and
    leaves it to the job to decide what is left to do (``avmc train`` does).
    """
    if executor not in EXECUTORS:
        raise InputError(f"unknown executor {executor!r}; allowed: {', '.join(EXECUTORS)}")
    if len({j.id for j in jobs}) != len(jobs):
        raise ValueError("job ids must be unique")
    root = Path(root)
    identities = _identities(jobs)
    summary = RunSummary()
    done: set[str] = set()
    for job in jobs if skip_finished else ():
        state = _check_finished(root, job, identities[job.id], log)
        if state:
            done.add(job.id)
            summary.skipped.append(job.id)
        elif state is None:
            summary.rerun.append(job.id)
    if done:
        log(f"{len(done)} of {len(jobs)} jobs already finished: skipped")
    workers = 1 if executor == "inline" else workers
    backend = {"ray": lambda: _RayBackend(ray_address, workers),
               "local": lambda: _PoolBackend(workers), "inline": _InlineBackend}[executor]()
    pending = [j for j in jobs if j.id not in done]
    failed: set[str] = set()
    broken_retries: dict[str, int] = {}
    running: dict[str, Job] = {}
    try:
        with _stop_on_signals():
            while True:
                # a failure blocks what needs it, transitively
                blocked = {j.id for j in pending if any(n in failed for n in j.needs)}
                failed |= blocked
                summary.blocked += sorted(blocked)
                pending = [j for j in pending if j.id not in blocked]
                ready = [j for j in pending if all(n in done for n in j.needs)]
                while ready and len(running) < workers:
                    job = ready.pop(0)
                    pending.remove(job)
                    running[job.id] = job
                    backend.submit(job, str(root), identities[job.id])
                    log(f"started {job.id}")
                if not running:
                    break
                try:
                    outcomes = backend.wait_any()
                except ExecutorLost as err:  # what finished is kept; a rerun resumes
                    _lose_running(err, running, summary, f"{len(done)} of {len(jobs)}", log)
                    break
                for outcome in outcomes:
                    job = running.pop(outcome["id"])
                    if outcome.get("broken") and broken_retries.get(job.id, 0) < \
                            BROKEN_POOL_RETRIES:
                        broken_retries[job.id] = broken_retries.get(job.id, 0) + 1
                        pending.insert(0, job)
                        log(f"job {job.id}: a worker died while it ran; it runs again")
                    elif outcome["ok"]:
                        done.add(job.id)
                        summary.done.append(job.id)
                        log(f"finished {job.id} ({outcome['wall_s']:.0f} s; "
                            f"{len(done)}/{len(jobs)})")
                    else:
                        failed.add(job.id)
                        summary.failed.append(job.id)
                        log(f"job {job.id} failed: {outcome['error']}")
    except KeyboardInterrupt as err:
        backend.terminate()
        raise StudyInterrupted(f"stopped: {len(done)} of {len(jobs)} jobs finished, "
                               f"{len(running)} stopped; rerun the same command to resume"
                               ) from err
    finally:
        backend.close()
    summary.blocked += [j.id for j in pending if j.id not in summary.blocked]
    return summary


def _lose_running(err: ExecutorLost, running: dict[str, Job], summary: RunSummary,
                  finished: str, log: Callable[[str], Any]) -> None:
    """Every job ``running`` lost with its executor: failed, and said once."""
    summary.lost = str(err)
    summary.failed += list(running)
    log(f"{err}: {finished} jobs finished, {len(running)} lost while running "
        f"({', '.join(running)}); rerun the same command against a live cluster to resume")
    running.clear()


# ----------------------------------------------------------------------------- executors
class _PoolBackend:
    """A process pool of spawned workers; a dead worker breaks the pool, which is replaced."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.futures: dict[Future, str] = {}
        self.pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn"),
                                   initializer=_worker_init)

    def submit(self, job: Job, root: str, identity: str) -> None:
        self.futures[self.pool.submit(run_job, job, root, identity)] = job.id

    def wait_any(self) -> list[dict]:
        finished, _ = wait(list(self.futures), return_when=FIRST_COMPLETED)
        outcomes, broken = [], False
        for future in finished:
            job_id = self.futures.pop(future)
            try:
                outcomes.append(future.result())
            except BrokenProcessPool as err:
                broken = True
                outcomes.append({"id": job_id, "ok": False, "broken": True,
                                 "error": f"worker died: {err}", "wall_s": math.nan})
        if broken:  # every job still in the broken pool is lost with it
            for job_id in list(self.futures.values()):
                outcomes.append({"id": job_id, "ok": False, "broken": True,
                                 "error": "worker pool broke", "wall_s": math.nan})
            self.futures.clear()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new_pool()
        return outcomes

    def terminate(self) -> None:
        """Stop every worker now (their jobs' folders keep what they had finished)."""
        terminate = getattr(self.pool, "terminate_workers", None)  # Python >= 3.14
        if terminate is not None:
            terminate()
            return
        for process in list(getattr(self.pool, "_processes", {}).values()):
            process.terminate()

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


class _InlineBackend:
    """One job at a time in this process (tracebacks and signals as usual)."""

    def __init__(self) -> None:
        self.queue: list[tuple[Job, str, str]] = []

    def submit(self, job: Job, root: str, identity: str) -> None:
        self.queue.append((job, root, identity))

    def wait_any(self) -> list[dict]:
        return [run_job(*self.queue.pop(0))]

    def terminate(self) -> None:
        self.queue.clear()

    def close(self) -> None:
        pass


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """InputError in seconds unless a Ray head answers at HOST:PORT ("auto" and ray:// are
    left to Ray)."""
    import socket

    if address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--ray-address must be HOST:PORT (or auto), got {address!r}")
    # a Ray head's GCS is a gRPC server: to HTTP/2's connection preface it answers with a
    # SETTINGS frame (type 4) at once; anything else on the port would have ray.init retry
    # for minutes
    preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
    head = b""
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as conn:
            conn.sendall(preface)
            while len(head) < 9 and (chunk := conn.recv(9 - len(head))):
                head += chunk
    except OSError as err:
        if not head and not isinstance(err, TimeoutError):
            raise InputError(f"no Ray cluster answers at {address} ({err.strerror or err}); "
                             f"start one with `ray start --head` or leave out --ray-address"
                             ) from None
    if len(head) < 9 or head[3] != 4:
        raise InputError(f"{address} is open but is not a Ray head (no gRPC answer within "
                         f"{timeout_s:g} s); give the address `ray start --head` printed, "
                         f"or leave out --ray-address")


RAY_PROBE_EVERY_S = 2.0  # how often a wait on Ray jobs checks that the cluster's head answers


class _RayBackend:
    """The same jobs as Ray tasks (a local Ray, or a cluster at ``address``)."""

    def __init__(self, address: str | None, workers: int) -> None:
        import ray

        self.ray = ray
        # workers of a cluster started by hand do not inherit the driver's environment: pass
        # what the jobs read (the OpenGL platform of the video jobs)
        runtime_env = {"env_vars": {k: os.environ[k] for k in ("MUJOCO_GL",)
                                    if k in os.environ}}
        if not ray.is_initialized():
            if address:
                check_ray_address(address)
                try:
                    ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
                except ConnectionError as err:  # "auto" with no cluster running, for one
                    raise InputError(f"--ray-address {address}: {err}") from None
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         runtime_env=runtime_env)
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        # the head to watch (None where this Ray does not say: then Ray's own timeout holds)
        self.gcs_address = getattr(ray.get_runtime_context(), "gcs_address", None)
        self.refs: dict[Any, str] = {}

    def submit(self, job: Job, root: str, identity: str) -> None:
        self.refs[self.remote.remote(job, root, identity)] = job.id

    def wait_any(self) -> list[dict]:
        """The outcomes of the jobs that end next; ExecutorLost, within seconds, where the
        cluster's head stops answering (before Ray's own timeout ends this process)."""
        while not (ready := self.ray.wait(list(self.refs), num_returns=1,
                                          timeout=RAY_PROBE_EVERY_S)[0]):
            self._check_head()
        outcomes = []
        for ref in ready:
            job_id = self.refs.pop(ref)
            try:
                outcomes.append(self.ray.get(ref))
            except Exception as err:  # noqa: BLE001 - a dead Ray worker fails its job
                self._check_head()  # not resubmitted to a cluster that is gone
                outcomes.append({"id": job_id, "ok": False, "broken": True,
                                 "error": f"worker died: {err}", "wall_s": math.nan})
        return outcomes

    def _check_head(self) -> None:
        """ExecutorLost if the head's GCS port refuses connections twice, a second apart."""
        import socket

        if not self.gcs_address or ":" not in self.gcs_address:
            return
        host, _, port = self.gcs_address.rpartition(":")
        for attempt in range(2):
            try:
                socket.create_connection((host, int(port)), timeout=2.0).close()
                return
            except OSError:
                if attempt == 0:
                    time.sleep(1.0)
        self.refs.clear()
        with suppress(Exception):
            self.ray.shutdown()  # disconnects: Ray would end this process ~60 s later
        raise ExecutorLost(f"the Ray cluster at {self.gcs_address} stopped answering")

    def terminate(self) -> None:
        for ref in self.refs:
            self.ray.cancel(ref, force=True)
        self.refs.clear()

    def close(self) -> None:
        pass


def _ray_job(job: Job, root: str, identity: str) -> dict:
    _one_core()
    return run_job(job, root, identity)
