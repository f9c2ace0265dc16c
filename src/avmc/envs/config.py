"""The settings of :class:`~avmc.envs.reach.ReachEnv`, typed, and how a user's choices become them.

:class:`EnvConfig` is the one form the env's settings travel in, from the command line to the
env; JSON only at file and job boundaries (``model_dump(mode="json")`` / ``EnvConfig(**record)``).
Each default is stated once, here (and the gain ranges in ``control/gains.py``).

What a user chooses (:class:`EnvChoice`) is applied in one order, later wins:

1. the defaults below, or a trained run's own settings in their place (``avmc eval --controller
   RUN`` evaluates a policy in the env it was trained in);
2. the task family (``--family``, envs/families.py);
3. the reading (``--reading``, envs/readings.py): where links 4 and 6 are pulled, which torque
   eq. 9 charges;
4. single settings (``--node-reference``, ``--torque-limit``, ``--lambda-force``, ...).

A trained run's node configuration is not changed by a choice: a different ``--nodes`` is refused
(experiments/controllers.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from avmc.control.configuration import DEFAULT_CONFIGURATION, NodeConfiguration
from avmc.control.gains import (
    DEFAULT_DAMPING_RANGE_N_S_PER_M,
    DEFAULT_STIFFNESS_RANGE_N_PER_M,
    GainBox,
)
from avmc.control.passivity import TankSettings
from avmc.control.references import NodeReference
from avmc.envs.families import family_settings
from avmc.envs.readings import DEFAULT_READING, READINGS, reading_of, reading_settings

__all__ = ["Disturbances", "EnvChoice", "EnvConfig", "TaskMotion"]


class Disturbances(BaseModel):
    """What the controller does not know (robustness evaluation; all off by default).

    * a push: one impulse on the hand per episode, at a uniformly random time in [0.2, 2.0] s and
      a random horizontal direction, applied as a force over one step;
    * a payload on the hand: its mass is added to the hand body and its weight is not
      compensated (the hand's gravity compensation covers only the hand's own mass); either
      the same in every episode (``payload_kg``) or drawn with each scenario, uniform in
      ``payload_range_kg`` (the adaptive task: the best gains differ from episode to episode,
      and the sag the payload causes is what a policy can sense);
    * dry friction on every joint (MuJoCo ``frictionloss``);
    * Gaussian noise on the node positions and velocities the controller and the policy measure
      (the Jacobians stay exact; metrics use the true state);
    * an actuation delay: the task torque computed at a step reaches the motors
      ``actuation_delay_steps`` physics steps later (a number drawn per episode, uniform in the
      inclusive range; the sensing-to-torque latency of a real loop, which the policy is not
      shown). Gravity compensation is not delayed (MuJoCo applies it, as the robot's own
      controller would).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    push_impulse_n_s: float = Field(0.0, ge=0)
    payload_kg: float = Field(0.0, ge=0, le=10)
    payload_range_kg: tuple[float, float] | None = None
    joint_friction_nm: float = Field(0.0, ge=0)
    position_noise_m: float = Field(0.0, ge=0)
    velocity_noise_m_s: float = Field(0.0, ge=0)
    actuation_delay_steps: tuple[int, int] = (0, 0)

    @model_validator(mode="after")
    def _payload_range(self) -> Disturbances:
        r = self.payload_range_kg
        if r is not None and not 0.0 <= r[0] <= r[1] <= 10.0:
            raise ValueError(f"payload_range_kg must satisfy 0 <= low <= high <= 10, got {r}")
        d = self.actuation_delay_steps
        if not 0 <= d[0] <= d[1] <= 24:
            raise ValueError(f"actuation_delay_steps must satisfy 0 <= low <= high <= 24 (0.1 s), "
                             f"got {d}")
        return self


class TaskMotion(BaseModel):
    """What moves within an episode (robot/scenario.py; the ``dynamic`` family; all off by
    default: the paper's task stands still). Ranges are drawn per episode.

    * ``target_jump_s``: the target jumps, at a time in this range [s], to a second target of
      the target box ``target_jump_distance_m`` from the first (the policy sees the target);
    * ``obstacle_entry_distance_m``: each obstacle starts this much farther from the straight
      path than where it comes to rest, and enters at ``obstacle_entry_speed_m_s`` from a time in
      ``obstacle_entry_start_s`` (moved as a mocap body; its contact damps the relative speed).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    target_jump_s: tuple[float, float] | None = None
    target_jump_distance_m: tuple[float, float] = (0.10, 0.25)
    obstacle_entry_distance_m: tuple[float, float] | None = None
    obstacle_entry_speed_m_s: tuple[float, float] = (0.05, 0.25)
    obstacle_entry_start_s: tuple[float, float] = (0.0, 1.0)

    @model_validator(mode="after")
    def _ranges(self) -> TaskMotion:
        for name in type(self).model_fields:
            value = getattr(self, name)
            if value is not None and not 0.0 <= value[0] <= value[1]:
                raise ValueError(f"{name} must satisfy 0 <= low <= high, got {value}")
        return self


class EnvConfig(BaseModel):
    """Settings of :class:`ReachEnv`; unknown keys and out-of-range values are rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    configuration: str = DEFAULT_CONFIGURATION
    # the readings of the paper's text (envs/readings.py, docs/design-choices.md): where links
    # 4 and 6 are pulled (control/references.py) and which torque eq. 9 charges
    node_reference: NodeReference = READINGS[DEFAULT_READING]["node_reference"]
    torque_term: Literal["total", "task"] = READINGS[DEFAULT_READING]["torque_term"]
    torque_limit: Literal["paper", "franka"] = "paper"
    episode_steps: int = Field(600, gt=0)
    lambda_torque: float = Field(1e-4, ge=0)
    lambda_force: float = Field(1e-4, ge=0)
    stiffness_range_n_per_m: tuple[float, float] = DEFAULT_STIFFNESS_RANGE_N_PER_M
    damping_range_n_s_per_m: tuple[float, float] = DEFAULT_DAMPING_RANGE_N_S_PER_M
    gain_scale: Literal["log", "linear"] = "log"
    n_obstacles: int = Field(1, ge=0, le=8)
    obstacle_observation: bool = False
    # what a real robot also measures (off by default: eq. 5 is the paper's observation):
    # the contact force at the hand (a wrist sensor), the joint torques tau, time in episode
    observe_contact_force: bool = False
    observe_joint_torques: bool = False
    observe_time: bool = False
    # the policy's period in physics steps: its gains are held for this many 1/240 s steps
    # (1: every step, the paper's; the controller runs every step whatever it is)
    control_every: int = Field(1, ge=1, le=60)
    # the "fragile" task family (docs/training.md): each obstacle's cost of being pressed,
    # drawn per episode log-uniform in this range, and shown to the policy (log10(cost) / 2)
    obstacle_cost_range: tuple[float, float] | None = None
    observe_obstacle_cost: bool = False
    safety_filter: Literal["none", "tank"] = "none"  # the passivity filter (control/passivity.py)
    tank: TankSettings = TankSettings()
    disturbances: Disturbances = Disturbances()
    motion: TaskMotion = TaskMotion()  # what moves within an episode (the dynamic family)
    # alpha, beta, ... held at these values whatever the policy asks (the Fig. 7 heatmaps)
    coordination_override: tuple[float, ...] | None = None
    # info["stored_energy_j"] after each step: the strict energy V + eps dU/dt at the step's
    # gains (+ the tank's energy with the filter on); what Lyapunov PPO's energy candidate reads
    report_stored_energy: bool = False

    @field_validator("configuration")
    @classmethod
    def _known_configuration(cls, name: str) -> str:
        return NodeConfiguration.parse(name).name

    @model_validator(mode="after")
    def _override_fits(self) -> EnvConfig:
        override = self.coordination_override
        if override is not None:
            n = NodeConfiguration.parse(self.configuration).n_coordination
            if len(override) != n or not all(0.0 <= c <= 1.0 for c in override):
                raise ValueError(f"coordination_override must be {n} numbers in [0, 1] for "
                                 f"{self.configuration}, got {override}")
        costs = self.obstacle_cost_range
        if costs is not None and not 0.0 < costs[0] <= costs[1]:
            raise ValueError(f"obstacle_cost_range must satisfy 0 < low <= high, got {costs}")
        if self.observe_obstacle_cost and self.n_obstacles == 0:
            raise ValueError("observe_obstacle_cost needs n_obstacles >= 1")
        return self

    @property
    def reading(self) -> str:
        """The name of the reading these settings are in (envs/readings.py)."""
        return reading_of(self.node_reference, self.torque_term)

    @property
    def n_nodes(self) -> int:
        return NodeConfiguration.parse(self.configuration).n_nodes

    def gain_box(self) -> GainBox:
        """The action box these settings define."""
        return GainBox(NodeConfiguration.parse(self.configuration), self.stiffness_range_n_per_m,
                       self.damping_range_n_s_per_m, gain_scale=self.gain_scale)


@dataclass(frozen=True)
class EnvChoice:
    """What a user chose of the env, applied in the order of the module docstring: a family, a
    reading, then single settings (None: not given), and the node configuration."""

    family: str | None = None
    reading: str | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    configuration: str | None = None

    def overrides(self) -> dict[str, Any]:
        """The settings this choice changes (without the configuration), as JSON-able data."""
        family = family_settings(self.family) if self.family is not None else {}
        reading = reading_settings(self.reading) if self.reading is not None else {}
        single = {k: v for k, v in self.settings.items() if v is not None}
        return {**family, **reading, **single}

    def apply(self, base: EnvConfig | None = None) -> EnvConfig:
        """``base`` (default: the defaults) changed by this choice; a configuration chosen here
        replaces the base's."""
        settings = base.model_dump() if base is not None else {}
        settings.update(self.overrides())
        if self.configuration is not None:
            settings["configuration"] = self.configuration
        return EnvConfig(**settings)
