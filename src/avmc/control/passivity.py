"""A passivity filter for time-varying VMC gains: an energy tank with a stiffness rate limit.

With constant gains the virtual springs are conservative and the dampers dissipate, so the arm
with VMC is passive. A policy that changes the stiffness on the fly injects energy: raising the
effective stiffness k_i = w_i Kp_i of a spring stretched by e_i adds 1/2 (k_i' - k_i) |e_i|^2.
Following Ferraguti et al. (2013, "A tank-based approach to impedance control with variable
stiffness"), that energy must come from a tank that only the dampers fill:

* the tank gains what the virtual dampers dissipated in the last step,
  dt * sum_i w_i Kd_i pdot_i(t-1) . pdot_i(t), and the energy released by stiffness decreases,
  up to ``max_energy_j`` (the excess is simply not stored);
* a stiffness increase is paid from the tank; if the tank cannot pay it all, every increase is
  scaled by the same factor s in [0, 1) so that the tank ends empty ("refused" energy: (1 - s) P);
* before that, Kp may change by at most ``stiffness_rate_n_per_m_s`` * dt per step.

So, apart from external work and integration error, E_arm + V_springs + E_tank never grows. The
filter acts on the stiffness only; damping and the coordination weights pass unchanged (a weight
change moves k_i and is paid like any stiffness change, through Kp). Torque saturation (eq. 4) is
outside this argument: the bound is for the unsaturated law.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from avmc.control.configuration import stick_breaking
from avmc.control.vmc import spring_stretch2

__all__ = ["EnergyTank", "tank_filter", "TankSettings"]


class TankSettings(BaseModel):
    """Parameters of the energy tank and the rate limit."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    initial_energy_j: float = Field(0.5, ge=0)
    max_energy_j: float = Field(2.0, gt=0)
    stiffness_rate_n_per_m_s: float = Field(20_000.0, gt=0)  # the full range in ~0.07 s


@njit(cache=True)
def _remember(stiffness, damping, velocity, weights, prev_stiffness, prev_effective,
              prev_damping_w, prev_velocity):  # pragma: no cover - numba
    """What the next step's filter needs of the gains just let through."""
    for i in range(stiffness.shape[0]):
        prev_stiffness[i] = stiffness[i]
        prev_effective[i] = weights[i] * stiffness[i]
        prev_damping_w[i] = weights[i] * damping[i]
        for c in range(3):
            prev_velocity[i, c] = velocity[i, c]


@njit(cache=True)
def tank_filter(
    stiffness, damping, coordination, position, velocity, reference, dt,
    state, prev_stiffness, prev_effective, prev_damping_w, prev_velocity, weights,
    initial_energy, max_energy, rate,
):  # pragma: no cover - numba
    """Filter ``stiffness`` (k,) in place; returns (changed, refused energy [J]).

    ``state`` = [tank energy, started (0/1)]; the prev_* arrays are the filter's memory.
    """
    k = stiffness.shape[0]
    stick_breaking(coordination, weights)
    changed = False
    if state[1] == 0.0:  # first step of an episode: the initial gains define the system
        state[0] = initial_energy
        state[1] = 1.0
        _remember(stiffness, damping, velocity, weights, prev_stiffness, prev_effective,
                  prev_damping_w, prev_velocity)
        return False, 0.0
    energy = state[0]
    # what the dampers dissipated during the last step
    for i in range(k):
        dot = 0.0
        for c in range(3):
            dot += prev_velocity[i, c] * velocity[i, c]
        energy += dt * prev_damping_w[i] * max(dot, 0.0)
    # rate limit on Kp
    step = rate * dt
    for i in range(k):
        low, high = prev_stiffness[i] - step, prev_stiffness[i] + step
        if stiffness[i] < low or stiffness[i] > high:
            stiffness[i] = min(max(stiffness[i], low), high)
            changed = True
    # energy of the stiffness change at the current stretch
    paid, released = 0.0, 0.0
    for i in range(k):
        e2 = spring_stretch2(reference, position, i)  # the spring of eq. 1, as the law uses it
        delta = weights[i] * stiffness[i] - prev_effective[i]
        if delta > 0.0:
            paid += 0.5 * delta * e2
        else:
            released -= 0.5 * delta * e2
    energy += released
    refused = 0.0
    if paid > energy:
        scale = energy / paid
        refused = paid - energy
        for i in range(k):
            delta = weights[i] * stiffness[i] - prev_effective[i]
            if delta > 0.0:
                stiffness[i] = (prev_effective[i] + scale * delta) / weights[i]
        energy = 0.0
        changed = True
    else:
        energy -= paid
    state[0] = min(energy, max_energy)
    _remember(stiffness, damping, velocity, weights, prev_stiffness, prev_effective,
              prev_damping_w, prev_velocity)
    return changed, refused


@dataclass
class EnergyTank:
    """The filter's state for one episode of a k-node configuration (see module docstring)."""

    settings: TankSettings
    n_nodes: int

    def __post_init__(self) -> None:
        k = self.n_nodes
        self._state = np.zeros(2)
        self._prev_stiffness, self._prev_effective = np.zeros(k), np.zeros(k)
        self._prev_damping_w, self._prev_velocity = np.zeros(k), np.zeros((k, 3))
        self._weights = np.zeros(k)

    def reset(self) -> None:
        self._state[:] = 0.0

    def snapshot(self) -> tuple[np.ndarray, ...]:
        """The filter's memory (copies), for :meth:`restore`."""
        return tuple(a.copy() for a in (self._state, self._prev_stiffness, self._prev_effective,
                                        self._prev_damping_w, self._prev_velocity))

    def restore(self, snapshot: tuple[np.ndarray, ...]) -> None:
        for target, saved in zip((self._state, self._prev_stiffness, self._prev_effective,
                                  self._prev_damping_w, self._prev_velocity), snapshot,
                                 strict=True):
            target[:] = saved

    @property
    def energy_j(self) -> float:
        return float(self._state[0])

    def filter(self, gains, position_m: np.ndarray, velocity_m_s: np.ndarray,
               reference_m: np.ndarray, dt: float) -> tuple[bool, float]:
        """Filter ``gains.stiffness_n_per_m`` in place, the springs pulling to
        ``reference_m`` (k, 3); (changed, refused energy [J])."""
        s = self.settings
        return tank_filter(gains.stiffness_n_per_m, gains.damping_n_s_per_m, gains.coordination,
                           position_m, velocity_m_s, reference_m, dt, self._state,
                           self._prev_stiffness, self._prev_effective, self._prev_damping_w,
                           self._prev_velocity, self._weights, s.initial_energy_j,
                           s.max_energy_j, s.stiffness_rate_n_per_m_s)
