"""Model and statistics files read without running code from them.

An SB3 model file's ``data`` holds fields pickled with cloudpickle (its spaces, policy class,
schedules, buffers), and a VecNormalize file is a pickle: unpickled as they are, either can
run any code it names (a ``:serialized:`` field, a ``__reduce__``). Here they are read with an
unpickler that builds only the kinds of objects such files hold (numpy arrays and scalars,
Gymnasium spaces, SB3's policies, buffers, schedules, noises and statistics, torch's
activation layers and optimizers, avmc's settings dataclasses) and refuses any other name
with an InputError; the weights (``*.pth``) SB3 already reads with
``torch.load(weights_only=True)``. A torch tensor pickled in a field (ARS's ``weights``) is
refused: rebuilding one can run ``torch.load`` without ``weights_only``.
"""

from __future__ import annotations

import base64
import dataclasses
import importlib
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

from avmc.errors import InputError

__all__ = ["load_model", "model_objects", "restricted_loads", "read_vec_normalize"]

# functions and builtins a pickle of data calls to rebuild it
_CALLABLES = {
    *((m, n) for m in ("numpy._core.numeric", "numpy.core.numeric") for n in ("_frombuffer",)),
    *((m, n) for m in ("numpy._core.multiarray", "numpy.core.multiarray")
      for n in ("_reconstruct", "scalar")),
    ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("collections", "deque"), ("collections", "OrderedDict"), ("copyreg", "_reconstructor"),
    *(("builtins", n) for n in ("object", "set", "frozenset", "slice", "complex", "bytearray",
                                "tuple", "list", "dict", "float", "int", "bool", "str")),
}
_SCHEDULES = ("FloatSchedule", "ConstantSchedule", "LinearSchedule")
_PACKAGES = ("numpy.", "gymnasium.spaces", "stable_baselines3.", "sb3_contrib.", "avmc.",
             "torch.nn.modules.activation", "torch.optim.")


def _allowed_class(module: str, name: str, cls: Any) -> bool:
    """Whether ``cls`` is a kind of object a model or statistics file holds."""
    if not isinstance(cls, type):
        return False
    if module.startswith("numpy.random.") and name in ("PCG64", "PCG64DXSM", "MT19937", "Philox",
                                                       "SFC64", "SeedSequence"):
        return True
    if module.startswith("numpy.dtypes"):
        return True
    if module == "numpy":  # a scalar type (numpy.float32)
        import numpy as np

        return issubclass(cls, np.generic)
    if module.startswith("gymnasium.spaces"):
        from gymnasium.spaces import Space

        return issubclass(cls, Space)
    if module.startswith("torch.nn.modules.activation"):
        return True
    if module.startswith("torch.optim."):  # a policy's optimizer_class
        from torch.optim import Optimizer

        return issubclass(cls, Optimizer)
    if module.startswith(("stable_baselines3.", "sb3_contrib.")):
        from enum import Enum

        from stable_baselines3.common.buffers import BaseBuffer
        from stable_baselines3.common.noise import ActionNoise
        from stable_baselines3.common.policies import BasePolicy
        from stable_baselines3.common.running_mean_std import RunningMeanStd
        from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
        from stable_baselines3.common.vec_env import VecNormalize

        kinds = (BasePolicy, BaseBuffer, RunningMeanStd, VecNormalize, ActionNoise,
                 BaseFeaturesExtractor)
        return (issubclass(cls, kinds)
                or module == "stable_baselines3.common.utils" and name in _SCHEDULES
                # TrainFreq (a NamedTuple), TrainFrequencyUnit, GoalSelectionStrategy (Enums)
                or issubclass(cls, tuple | Enum))
    if module.startswith("avmc."):
        from pydantic import BaseModel

        return dataclasses.is_dataclass(cls) or issubclass(cls, BaseModel)
    return False


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _CALLABLES:
            return super().find_class(module, name)
        if (module == "numpy" or module.startswith(_PACKAGES)) and "." not in name:
            try:
                found = getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError):
                found = None
            if found is not None and _allowed_class(module, name, found):
                return found
        raise pickle.UnpicklingError(f"it names {module}.{name}, which no model or statistics "
                                     f"file needs: refused (a pickle can run what it names)")


def restricted_loads(data: bytes) -> Any:
    """The object pickled in ``data``, built from the allowed kinds only
    (pickle.UnpicklingError naming anything else)."""
    return _DataUnpickler(io.BytesIO(data)).load()


def model_objects(path: Path) -> dict[str, Any]:
    """Every pickled (``:serialized:``) field of the SB3 model file ``path``, read by
    :func:`restricted_loads`: SB3's ``custom_objects``, so that it unpickles none itself.
    InputError naming the field that holds anything else."""
    try:
        with zipfile.ZipFile(path) as archive:
            fields = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, OSError, ValueError, RecursionError) as err:
        raise InputError(f"{path} cannot be loaded as an SB3 model ({type(err).__name__}: "
                         f"{str(err)[:100]})") from None
    if not isinstance(fields, dict):
        raise InputError(f"{path} cannot be loaded as an SB3 model: its data is no object")
    objects = {}
    for key, value in fields.items():
        if isinstance(value, dict) and ":serialized:" in value:
            try:
                objects[key] = restricted_loads(base64.b64decode(str(value[":serialized:"])))
            except Exception as err:  # noqa: BLE001 - whatever a damaged pickle raises
                raise InputError(f"{path} cannot be loaded: its field {key!r} is no data "
                                 f"avmc reads ({type(err).__name__}: {str(err)[:160]})"
                                 ) from None
    return objects


def load_model(algorithm: Any, path: Path, **kwargs: Any) -> Any:
    """``algorithm.load(path, **kwargs)`` with every pickled field read by
    :func:`model_objects` (``kwargs``' own ``custom_objects`` win)."""
    objects = {**model_objects(Path(path)), **kwargs.pop("custom_objects", {})}
    return algorithm.load(path, custom_objects=objects, **kwargs)


def read_vec_normalize(path: Path) -> Any:
    """The VecNormalize pickled in ``path`` (no venv attached), read by
    :func:`restricted_loads`; InputError if it is anything else."""
    from stable_baselines3.common.vec_env import VecNormalize

    try:
        value = restricted_loads(Path(path).read_bytes())
    except Exception as err:  # noqa: BLE001 - whatever a damaged or foreign pickle raises
        raise InputError(f"{path} is not a VecNormalize ({type(err).__name__}: "
                         f"{str(err)[:160]})") from None
    if not isinstance(value, VecNormalize):
        raise InputError(f"{path} is not a VecNormalize (it holds {type(value).__name__})")
    return value
