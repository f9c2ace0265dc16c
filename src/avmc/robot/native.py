"""MuJoCo's ``mj_step1`` and ``mj_step2`` callable from numba kernels.

The library the ``mujoco`` bindings loaded (``libmujoco`` beside them) is made visible to LLVM,
and the two functions are declared as numba external functions of the addresses of an
``MjModel`` and an ``MjData`` (their ``_address``): a kernel that calls them is cached like any
other (the symbols are resolved by name when it loads). :class:`~avmc.robot.scene.Scene`
steps through one such kernel, the obstacles' reaction and the stability check included,
instead of four calls from Python. ``AVAILABLE`` is False where the library is not found
(then the Python path runs) or ``AVMC_NATIVE_STEP=0``.
"""

from __future__ import annotations

import glob
import os

import mujoco
from numba import types

__all__ = ["AVAILABLE", "library_path", "mj_step1", "mj_step2"]


def library_path() -> str | None:
    """The MuJoCo shared library the Python bindings use (None if not exactly one is found)."""
    folder = os.path.dirname(mujoco.__file__)
    found = [path for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll")
             for path in glob.glob(os.path.join(folder, pattern))]
    return found[0] if len(found) == 1 else None


def _load() -> bool:
    if os.environ.get("AVMC_NATIVE_STEP", "1") == "0":
        return False
    path = library_path()
    if path is None:
        return False
    import ctypes

    import llvmlite.binding as llvm

    try:
        llvm.load_library_permanently(path)  # the same file: the handle the bindings hold
        library = ctypes.CDLL(path)
    except (OSError, RuntimeError):
        return False
    # the kernels must call the very functions the bindings call, not another copy's
    return all(llvm.address_of_symbol(name) == ctypes.cast(getattr(library, name),
                                                           ctypes.c_void_p).value
               for name in ("mj_step1", "mj_step2"))


AVAILABLE = _load()
# void mj_step1(const mjModel* m, mjData* d), with the pointers as integers
mj_step1 = types.ExternalFunction("mj_step1", types.void(types.uintp, types.uintp))
mj_step2 = types.ExternalFunction("mj_step2", types.void(types.uintp, types.uintp))
