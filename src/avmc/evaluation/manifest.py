"""What a run folder records about how it was made: command, versions, seeds, timings."""

from __future__ import annotations

import platform
import subprocess
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

__all__ = ["git_commit", "manifest", "package_versions", "PACKAGES"]

# every package a result can depend on: the simulator, the learners (SB3 and sb3-contrib's
# algorithms, the fused learner's JAX), the searches, the advisor's client and encoder
PACKAGES = ("avmc", "mujoco", "numpy", "numba", "gymnasium", "scipy", "optuna",
            "stable-baselines3", "sb3-contrib", "torch", "jax", "jaxlib", "optax", "openai",
            "sentence-transformers")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


def git_commit() -> str | None:
    """The commit of the source tree avmc runs from, if it is a git checkout."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def manifest(seed: int | None, wall_time_s: float, **extra) -> dict:
    return {
        "command": sys.argv,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": package_versions(),
        "git_commit": git_commit(),
        "machine": {"platform": platform.platform(), "processor": platform.machine()},
        "seed": seed,
        "wall_time_s": wall_time_s,
        **extra,
    }
