"""The action box: how a policy action in [-1, 1]^n maps onto VMC gains (Theta_t, eq. 6).

Action layout for a configuration with nodes n_1 .. n_k:
[Kp_1 .. Kp_k, Kd_1 .. Kd_k, c_1 .. c_{k-1}]: 4-6-E has 8 numbers, 6-E 5, E 2. Each number in
[-1, 1] maps onto its range, the coordination factors affinely, the stiffness and damping either
affinely (``gain_scale="linear"``) or log-uniformly (``"log"``: equal action steps are equal gain
ratios; action 0 is the geometric mean of the range, 173 N/m and 15.5 N s/m by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from avmc.control.configuration import NodeConfiguration
from avmc.errors import InputError

__all__ = ["COORDINATION_RANGE", "DEFAULT_DAMPING_RANGE_N_S_PER_M",
           "DEFAULT_STIFFNESS_RANGE_N_PER_M", "GAIN_SCALES", "GainBox", "map_from_unit_box",
           "VMCGains"]

DEFAULT_STIFFNESS_RANGE_N_PER_M = (20.0, 1500.0)
DEFAULT_DAMPING_RANGE_N_S_PER_M = (2.0, 120.0)
COORDINATION_RANGE = (0.0, 1.0)


GAIN_SCALES = ("log", "linear")


@njit(cache=True)
def map_from_unit_box(action, low, half_span, log_scale, out):  # pragma: no cover - numba
    """u = low + half_span (clip(action, -1, 1) + 1), out = exp(u) where ``log_scale`` (low and
    half_span then in log units) else u; False if any action is not finite."""
    finite = True
    for i in range(out.shape[0]):
        a = action[i]
        if not np.isfinite(a):
            finite = False
            a = 0.0
        u = low[i] + half_span[i] * (min(max(a, -1.0), 1.0) + 1.0)
        out[i] = np.exp(u) if log_scale[i] else u
    return finite


@dataclass(slots=True)
class VMCGains:
    """Gains of every node and the coordination factors (alpha, beta, ...)."""

    stiffness_n_per_m: np.ndarray  # (k,)
    damping_n_s_per_m: np.ndarray  # (k,)
    coordination: np.ndarray  # (k - 1,), in [0, 1]

    def validate(self, configuration: NodeConfiguration) -> None:
        """Raise ValueError for wrong shapes, negative or non-finite gains."""
        k = configuration.n_nodes
        shapes = (self.stiffness_n_per_m.shape, self.damping_n_s_per_m.shape,
                  self.coordination.shape)
        if shapes != ((k,), (k,), (k - 1,)):
            raise InputError(f"gains for {configuration.name} need shapes ({k},), ({k},), "
                             f"({k - 1},); got {shapes}")
        for name, values in (("stiffness", self.stiffness_n_per_m),
                             ("damping", self.damping_n_s_per_m)):
            if not np.all(np.isfinite(values)) or np.any(values < 0):
                raise InputError(f"{name} gains must be finite and >= 0, got {values.tolist()}")
        c = self.coordination
        if not np.all(np.isfinite(c)) or np.any(c < 0) or np.any(c > 1):
            raise InputError(f"coordination factors must lie in [0, 1], got {c.tolist()}")


@dataclass(frozen=True)
class GainBox:
    """Ranges of the gains that actions in [-1, 1] map onto (the same for every node)."""

    configuration: NodeConfiguration
    stiffness_range_n_per_m: tuple[float, float] = DEFAULT_STIFFNESS_RANGE_N_PER_M
    damping_range_n_s_per_m: tuple[float, float] = DEFAULT_DAMPING_RANGE_N_S_PER_M
    coordination_range: tuple[float, float] = COORDINATION_RANGE
    gain_scale: str = "log"

    def __post_init__(self) -> None:
        if self.gain_scale not in GAIN_SCALES:
            raise InputError(f"gain_scale must be one of {GAIN_SCALES}, got {self.gain_scale!r}")
        for name in ("stiffness_range_n_per_m", "damping_range_n_s_per_m", "coordination_range"):
            low, high = getattr(self, name)
            if not (np.isfinite(low) and np.isfinite(high) and 0 <= low < high):
                raise InputError(f"{name} must satisfy 0 <= low < high, got {(low, high)}")
            if self.gain_scale == "log" and name != "coordination_range" and low <= 0:
                raise InputError(f"{name} must have low > 0 for gain_scale 'log', got "
                                 f"{(low, high)}")
        low, high = self.coordination_range
        if high > 1.0:
            raise InputError(f"coordination_range must lie within [0, 1], got {(low, high)}")

    @cached_property
    def action_dim(self) -> int:
        return 2 * self.configuration.n_nodes + self.configuration.n_coordination

    @cached_property
    def low(self) -> np.ndarray:
        k, c = self.configuration.n_nodes, self.configuration.n_coordination
        return np.concatenate([np.full(k, self.stiffness_range_n_per_m[0]),
                               np.full(k, self.damping_range_n_s_per_m[0]),
                               np.full(c, self.coordination_range[0])])

    @cached_property
    def high(self) -> np.ndarray:
        k, c = self.configuration.n_nodes, self.configuration.n_coordination
        return np.concatenate([np.full(k, self.stiffness_range_n_per_m[1]),
                               np.full(k, self.damping_range_n_s_per_m[1]),
                               np.full(c, self.coordination_range[1])])

    def action_names(self) -> list[str]:
        nodes = self.configuration.nodes
        return ([f"Kp_{n}" for n in nodes] + [f"Kd_{n}" for n in nodes]
                + list(self.configuration.coordination_names))

    def split(self, values: np.ndarray) -> VMCGains:
        k = self.configuration.n_nodes
        return VMCGains(values[:k], values[k : 2 * k], values[2 * k :])

    @cached_property
    def _log_scale(self) -> np.ndarray:
        k, c = self.configuration.n_nodes, self.configuration.n_coordination
        return np.array([self.gain_scale == "log"] * 2 * k + [False] * c)

    def _to_unit(self, values: np.ndarray) -> np.ndarray:
        """Gains in the units the action is affine in (log of the log-scaled gains)."""
        return np.where(self._log_scale, np.log(np.maximum(values, 1e-300)), values)

    @cached_property
    def _unit_low(self) -> np.ndarray:
        return self._to_unit(self.low)

    @cached_property
    def _half_span(self) -> np.ndarray:
        return 0.5 * (self._to_unit(self.high) - self._unit_low)

    @property
    def unit_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(low, half_span, log_scale): the arguments :func:`map_from_unit_box` maps an action
        with (the compiled loop's, envs/loop.py)."""
        return self._unit_low, self._half_span, self._log_scale

    def fill(self, action: np.ndarray, values_out: np.ndarray) -> bool:
        """Write the gains of an action (clipped to [-1, 1]) into ``values_out`` (layout as
        the action); False if the action is not finite."""
        return map_from_unit_box(action, self._unit_low, self._half_span, self._log_scale,
                                 values_out)

    def fill_many(self, actions: np.ndarray) -> np.ndarray:
        """:meth:`fill` for a batch (n, action_dim) at once (a non-finite entry maps as 0)."""
        a = np.clip(np.nan_to_num(np.asarray(actions, dtype=float), nan=0.0, posinf=0.0,
                                  neginf=0.0), -1.0, 1.0)
        unit = self._unit_low + self._half_span * (a + 1.0)
        return np.where(self._log_scale, np.exp(unit), unit)

    def to_gains(self, action: np.ndarray) -> VMCGains:
        """Map an action (clipped to [-1, 1]) onto gains; ValueError if it is not finite."""
        values = np.empty(self.action_dim)
        if not self.fill(action, values):
            raise InputError(f"action must be finite, got {np.asarray(action).tolist()}")
        return self.split(values)

    def to_action(self, gains: VMCGains) -> np.ndarray:
        """Inverse map; raises ValueError if a gain lies outside the box."""
        gains.validate(self.configuration)
        values = np.concatenate([gains.stiffness_n_per_m, gains.damping_n_s_per_m,
                                 gains.coordination])
        low, high = self.low, self.high
        outside = (values < low - 1e-9) | (values > high + 1e-9)
        if np.any(outside):
            names = [n for n, o in zip(self.action_names(), outside, strict=True) if o]
            raise InputError(f"gains {names} lie outside the action box "
                             f"[{low.tolist()}, {high.tolist()}]")
        action = (self._to_unit(values) - self._unit_low) / self._half_span - 1.0
        return np.clip(action, -1.0, 1.0)
