"""The policies PPO trains here, in NumPy, and their arrays saved beside a model.

SB3's ActorCriticPolicy with Tanh MLPs and a diagonal Gaussian, its mean action computed with
NumPy (the same float32 arithmetic as torch's, ~20 us a step) and, for a run that has it, read
from ``policy.npz`` (the actor's and critic's weights, the action bounds and the observation
normaliser's statistics): a policy served without importing torch or SB3, so that a text
reaches the conditioned policy's first action within about two seconds of a cold start
(``benchmarks/conditioned_latency.py``). This module imports neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ARRAYS_FILE", "arrays_policy", "mlp_forward", "numpy_policy", "save_policy_arrays"]

ARRAYS_FILE = "policy.npz"


def _layers(params: dict, prefix: str) -> list[tuple[Any, Any]]:
    """(weight, bias) of the Linear layers under ``prefix`` in order (torch's ``N.weight``)."""
    indices = sorted(int(name[len(prefix):].split(".")[0]) for name in params
                     if name.startswith(prefix) and name.endswith(".weight"))
    return [(params[f"{prefix}{i}.weight"], params[f"{prefix}{i}.bias"]) for i in indices]


def mlp_forward(params: dict, obs, xp=np) -> tuple[Any, Any]:
    """(mean action, value) of SB3's ActorCriticPolicy (separate Tanh MLPs for pi and vf,
    torch's weight layout y = x W^T + b), with NumPy or ``jax.numpy`` as ``xp``."""
    pi = vf = obs
    for w, b in _layers(params, "mlp_extractor.policy_net."):
        pi = xp.tanh(pi @ w.T + b)
    for w, b in _layers(params, "mlp_extractor.value_net."):
        vf = xp.tanh(vf @ w.T + b)
    mean = pi @ params["action_net.weight"].T + params["action_net.bias"]
    value = (vf @ params["value_net.weight"].T + params["value_net.bias"])[..., 0]
    return mean, value


def numpy_policy(params: dict):
    """:func:`mlp_forward` compiled for NumPy: weights transposed and contiguous once, the
    first layers of pi and vf stacked into one matmul (OpenBLAS's fixed cost per call, not
    arithmetic, is what 8 rows pay)."""
    pi = [(np.ascontiguousarray(w.T), b) for w, b in _layers(params, "mlp_extractor.policy_net.")]
    vf = [(np.ascontiguousarray(w.T), b) for w, b in _layers(params, "mlp_extractor.value_net.")]
    width = pi[0][0].shape[1]
    first_w = np.concatenate([pi[0][0], vf[0][0]], axis=1)
    first_b = np.concatenate([pi[0][1], vf[0][1]])
    action_w = np.ascontiguousarray(params["action_net.weight"].T)
    value_w = np.ascontiguousarray(params["value_net.weight"].T)
    action_b, value_b = params["action_net.bias"], params["value_net.bias"]

    def forward(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        both = np.tanh(obs @ first_w + first_b)
        h, g = both[..., :width], both[..., width:]
        for w, b in pi[1:]:
            h = np.tanh(h @ w + b)
        for w, b in vf[1:]:
            g = np.tanh(g @ w + b)
        return h @ action_w + action_b, (g @ value_w + value_b)[..., 0]

    return forward


def save_policy_arrays(path: Path, params: dict[str, np.ndarray], low: np.ndarray,
                       high: np.ndarray, vec_normalize: Any = None) -> None:
    """Write what :func:`arrays_policy` needs: the MLP's parameters (torch names), the action
    bounds and, if observations were normalised, VecNormalize's mean, var, epsilon and clip."""
    arrays = {f"param:{k}": v for k, v in params.items()
              if k.startswith(("mlp_extractor.", "action_net.", "value_net."))}
    arrays.update(action_low=np.asarray(low, np.float32), action_high=np.asarray(high, np.float32))
    if vec_normalize is not None and vec_normalize.norm_obs:
        rms = vec_normalize.obs_rms
        arrays.update(obs_mean=rms.mean, obs_var=rms.var,
                      obs_epsilon=np.float64(vec_normalize.epsilon),
                      obs_clip=np.float64(vec_normalize.clip_obs))
    with Path(path).open("wb") as f:
        np.savez(f, **arrays)


def arrays_policy(path: Path):
    """The deterministic policy (raw observation -> action) of a ``policy.npz``: VecNormalize's
    normalisation, the mean action, clipped to the action bounds, as SB3 and
    ``fused.deterministic_numpy_policy`` compute them."""
    with np.load(Path(path)) as data:
        arrays = {k: data[k] for k in data.files}
    forward = numpy_policy({k[len("param:"):]: v for k, v in arrays.items()
                            if k.startswith("param:")})
    low, high = arrays["action_low"], arrays["action_high"]
    if "obs_mean" in arrays:
        mean, scale = arrays["obs_mean"], np.sqrt(arrays["obs_var"] + arrays["obs_epsilon"])
        clip = float(arrays["obs_clip"])

        def act(obs: np.ndarray) -> np.ndarray:
            normal = np.clip((obs - mean) / scale, -clip, clip)
            return np.clip(forward(np.asarray(normal, dtype=np.float32))[0], low, high)
    else:
        def act(obs: np.ndarray) -> np.ndarray:
            return np.clip(forward(np.asarray(obs, dtype=np.float32))[0], low, high)
    return act
