import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
# the advisor's answer cache of the suite is its own (never the user's ~/.cache/avmc/llm); a
# test that needs a cache of its own still sets AVMC_CACHE_DIR itself
os.environ.setdefault("AVMC_CACHE_DIR", tempfile.mkdtemp(prefix="avmc-test-cache-"))
if os.environ.get("PYTEST_XDIST_WORKER"):  # one BLAS thread a worker: the cores are the workers'
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def pytest_collection_modifyitems(items):
    """The slow tests first, the slowest of them (a weight in ``@pytest.mark.slow(weight=N)``,
    about its seconds on 2 cores) first of all: with several workers (pytest-xdist) a long test
    that started last would be the suite's tail."""

    def weight(item) -> float:
        mark = item.get_closest_marker("slow")
        return -1.0 if mark is None else float(mark.kwargs.get("weight", 0.0))

    items.sort(key=weight, reverse=True)  # stable: file order within one weight
