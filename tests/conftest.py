import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
if "AVMC_CACHE_DIR" not in os.environ:  # pytest-xdist's workers inherit the main process's
    _scratch = tempfile.mkdtemp(prefix="avmc-test-")
    atexit.register(shutil.rmtree, _scratch, ignore_errors=True)
    # the advisor's answer cache of the suite is its own (never the user's ~/.cache/avmc/llm);
    # a test that needs a cache of its own still sets AVMC_CACHE_DIR itself
    os.environ["AVMC_CACHE_DIR"] = os.path.join(_scratch, "cache")
    # SB3 makes a folder SB3-<time> in the temp dir for each learn() without a log folder
    os.environ.setdefault("SB3_LOGDIR", os.path.join(_scratch, "sb3"))
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))  # set in pytest-xdist's workers
if WORKERS > 1:  # one BLAS thread a worker: the cores are the workers'
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def _weight(item) -> float:
    """About a test's seconds on 2 cores: ``@pytest.mark.slow(weight=N)``, 0 for the rest."""
    mark = item.get_closest_marker("slow")
    return 0.0 if mark is None else float(mark.kwargs.get("weight", 0.0))


def pytest_collection_modifyitems(items):
    """The slowest tests first, dealt so that each of pytest-xdist's workers starts with its
    share of them: its worksteal schedule hands worker k the k-th contiguous run of the items
    (equal counts) and lets an idle worker take the end of another's queue, so the weighted
    tests go to the lightest run (longest first), each run starting with its own, and the rest
    fill the runs to equal counts."""
    items.sort(key=_weight, reverse=True)  # stable: file order within one weight
    if WORKERS < 2:
        return
    heavy = [i for i in items if _weight(i) > 0]
    light = [i for i in items if _weight(i) == 0]
    runs: list[list] = [[] for _ in range(WORKERS)]
    load = [0.0] * WORKERS
    for item in heavy:
        k = load.index(min(load))
        runs[k].append(item)
        load[k] += _weight(item)
    size = [len(items) // WORKERS + (k >= WORKERS - len(items) % WORKERS)
            for k in range(WORKERS)]  # worksteal's split: len(pending) // nodes remaining
    for run, n in zip(runs, size, strict=True):
        while len(run) < n and light:
            run.append(light.pop(0))
    items[:] = [item for run in runs for item in run] + light
