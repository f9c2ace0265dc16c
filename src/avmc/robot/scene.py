"""The MuJoCo scene: the Panda, a floor, a target marker and compliant obstacle slots.

The simulator stays behind :class:`Scene`: the controller reads kinematics from ``scene.data``
and the environment drives it through :meth:`Scene.reset` and :meth:`Scene.step`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numba import njit

from avmc.robot import native, panda
from avmc.robot.contact import ContactGeoms, ObstacleSet, apply_obstacle_forces, obstacle_reaction
from avmc.robot.kinematics import DataViews
from avmc.robot.native import mj_step1, mj_step2
from avmc.robot.scenario import Scenario, entry_state

__all__ = ["ARM_CONTACT_GEOMS", "default_camera", "max_abs", "move_entering", "native_step",
           "Scene", "scene_xml", "StepResult", "STIFFNESS_COLOUR_RANGE_N_PER_M", "stiffness_rgba",
           "UNSTABLE_SPEED_RAD_S"]

ARM_CONTACT_GEOMS = (
    "link0_geom", "link1_geom", "link2_geom", "link3_geom", "link4_geom", "link5_geom",
    "link6_geom", "link7_geom", "hand_geom", "finger_left_geom", "finger_right_geom",
)
# what a wrist force sensor would measure: the contact forces on the hand and its fingers
HAND_GEOMS = ("hand_geom", "finger_left_geom", "finger_right_geom")
STIFFNESS_COLOUR_RANGE_N_PER_M = (300.0, 5000.0)
# Physically absurd joint speed [rad/s]: beyond it the step is declared unstable.
UNSTABLE_SPEED_RAD_S = 50.0
_BADQPOS, _BADQVEL, _BADQACC = _INSTABILITY_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)


@njit(cache=True)
def max_abs(values):  # pragma: no cover - numba
    """Largest |value|; NaN if any value is NaN."""
    largest = 0.0
    for v in values:
        if np.isnan(v):
            return np.nan
        largest = max(largest, abs(v))
    return largest


@njit(cache=True)
def stable_state(warning_counts, qvel):  # pragma: no cover - numba
    """False after a step MuJoCo flagged (a bad position, velocity or acceleration: it reset
    the state and counted a warning) or with a joint speed not finite or above
    UNSTABLE_SPEED_RAD_S (a NaN fails the "<" test)."""
    return (warning_counts[_BADQPOS] == 0 and warning_counts[_BADQVEL] == 0
            and warning_counts[_BADQACC] == 0 and max_abs(qvel) < UNSTABLE_SPEED_RAD_S)


@njit(cache=True)
def native_step(
    motor_torque, model_address, data_address, ctrl, qfrc_applied, geom_xpos, geom_xmat,
    geom_ids, radius, half_length, chain, center, obstacle_radius, stiffness, damping, xaxis,
    xanchor, qvel, obstacle_force_out, geom_force_out, energy_out, obstacle_velocity,
    warning_counts,
):  # pragma: no cover - numba
    """:meth:`Scene.step` in one call: the same operations in the same order; returns
    (F_rep, stable)."""
    ctrl[:] = motor_torque
    qfrc_applied[:] = 0.0
    force = obstacle_reaction(geom_xpos, geom_xmat, geom_ids, radius, half_length, chain,
                              center, obstacle_radius, stiffness, damping, xaxis, xanchor, qvel,
                              qfrc_applied, obstacle_force_out, geom_force_out, energy_out,
                              obstacle_velocity)
    mj_step2(model_address, data_address)
    mj_step1(model_address, data_address)
    return force, stable_state(warning_counts, qvel)


@njit(cache=True)
def move_entering(time_s, starts, rests, speeds, start_s, centers, velocities, mocap_pos,
                   mocap_ids):  # pragma: no cover - numba
    """Every entering obstacle's centre and velocity at ``time_s``, its mocap body with it."""
    for k in range(starts.shape[0]):
        entry_state(time_s, starts[k], rests[k], speeds[k], start_s[k], centers[k],
                    velocities[k])
        for c in range(3):
            mocap_pos[mocap_ids[k], c] = centers[k, c]


def default_camera() -> mujoco.MjvCamera:
    """A three-quarter view of the workspace in front of the robot."""
    camera = mujoco.MjvCamera()
    camera.lookat[:] = (0.35, 0.0, 0.35)
    camera.distance = 1.6
    camera.azimuth = 215.0
    camera.elevation = -18.0
    return camera


def stiffness_rgba(stiffness_n_per_m: float) -> np.ndarray:
    """Obstacle colour: soft = blue, stiff = red, on a log scale over the sampled range."""
    low, high = np.log(STIFFNESS_COLOUR_RANGE_N_PER_M)
    s = float(np.clip((np.log(stiffness_n_per_m) - low) / (high - low), 0.0, 1.0))
    return np.array([0.15 + 0.8 * s, 0.25, 0.95 - 0.8 * s, 0.75])


def scene_xml(n_obstacles: int = 1, torque_limit: str = "paper") -> str:
    """MJCF of the scene: the shipped arm plus floor, lights, target and obstacle mocap bodies."""
    limits = panda.torque_limits_nm(torque_limit)
    root = ET.fromstring(panda.panda_xml())
    joints = [j for j in root.iter("joint") if j.get("name") in panda.JOINT_NAMES]
    for joint, limit in zip(joints, limits, strict=True):
        joint.set("actuatorfrcrange", f"{-limit} {limit}")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", width="256",
                  height="256", rgb1="0.32 0.34 0.38", rgb2="0.26 0.28 0.31")
    ET.SubElement(asset, "material", name="floor", texture="grid", texrepeat="8 8")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth="1280", offheight="960")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5")
    # a 1024 shadow map (MuJoCo's default is 4096): the same picture, and a software-rendered
    # 640x480 frame (EGL without a GPU) 1.6-2.1x faster (benchmarks/render_speed.py)
    ET.SubElement(visual, "quality", shadowsize="1024")
    world = root.find("worldbody")
    ET.SubElement(world, "light", pos="0.5 -1 2.5", dir="-0.2 0.4 -1", diffuse="0.6 0.6 0.6")
    ET.SubElement(world, "geom", name="floor", type="plane", size="2 2 0.05", material="floor",
                  contype="1", conaffinity="0", group="0")
    target = ET.SubElement(world, "body", name="target", mocap="true", pos="0.5 0 0.4")
    ET.SubElement(target, "geom", name="target_geom", type="sphere", size="0.015",
                  rgba="0.1 0.9 0.2 0.9", contype="0", conaffinity="0", group="0")
    for i in range(n_obstacles):
        body = ET.SubElement(world, "body", name=f"obstacle{i}", mocap="true", pos="0 0 -1")
        ET.SubElement(body, "geom", name=f"obstacle{i}_geom", type="sphere", size="0.05",
                      rgba="0.5 0.5 0.5 0.75", contype="0", conaffinity="0", group="0")
    return ET.tostring(root, encoding="unicode")


@dataclass
class StepResult:
    """What one physics step did: the obstacle reaction and whether it stayed stable."""

    force_rep_n: float  # sum over obstacles of |F_k|
    unstable: bool
    reason: str = ""
    obstacle_force_n: list[float] = field(default_factory=list)  # |F_k| of each obstacle


class Scene:
    """A MuJoCo model and data for one environment, with the obstacle contact model attached.

    The step is split (``mj_step1`` / ``mj_step2``) so that kinematics in ``data`` always belong to
    the current state: after :meth:`reset` and after each :meth:`step`, ``site_xpos``, Jacobians and
    ``subtree_com`` are fresh for the controller.
    """

    def __init__(self, n_obstacles: int = 1, torque_limit: str = "paper") -> None:
        self.model = mujoco.MjModel.from_xml_string(scene_xml(n_obstacles, torque_limit))
        self.data = mujoco.MjData(self.model)
        self.torque_limit_nm = panda.torque_limits_nm(torque_limit)
        self.n_obstacle_slots = n_obstacles
        ids = [self.model.geom(name).id for name in ARM_CONTACT_GEOMS]
        self.contact_geoms = ContactGeoms.from_model(self.model, ids)
        self.geom_force_n = np.zeros((len(ids), 3))  # each contact geom's force, last step
        self.hand_rows = np.array([ARM_CONTACT_GEOMS.index(n) for n in HAND_GEOMS])
        self._target_mocap = self.model.body("target").mocapid[0]
        self._obstacle_mocap = [self.model.body(f"obstacle{i}").mocapid[0]
                                for i in range(n_obstacles)]
        self._obstacle_geom = [self.model.geom(f"obstacle{i}_geom").id for i in range(n_obstacles)]
        self.obstacles = ObstacleSet.from_spheres(())
        self._entries: tuple = ()
        self._rest_centers_m = np.zeros((0, 3))
        self.obstacle_force_n = np.zeros((0, 3))
        self.obstacle_energy_j = np.zeros(0)
        self.target_m = np.zeros(3)
        # Views into mjData (stable for its lifetime); reading them through data.* costs a wrapper.
        self.views = DataViews.of(self.data)
        self._ctrl, self._qfrc_applied = self.data.ctrl, self.data.qfrc_applied
        self._warnings = self.data.warning
        self._warning_counts = self._warnings.number  # a view into mjData
        # step through one numba kernel that calls MuJoCo itself (robot/native.py)
        self.native = native.AVAILABLE
        self.native_arguments = self._native_arrays()

    def _native_arrays(self) -> tuple:
        """The arguments of ``native_step`` after the torque: the current episode's obstacles
        (:meth:`reset` builds them anew)."""
        views, geoms, obstacles = self.views, self.contact_geoms, self.obstacles
        return (self.model._address, self.data._address, self._ctrl, self._qfrc_applied,
                views.geom_xpos, views.geom_xmat, geoms.geom_ids, geoms.radius_m,
                geoms.half_length_m, geoms.chain, obstacles.center_m, obstacles.radius_m,
                obstacles.stiffness_n_per_m, obstacles.damping_n_s_per_m, views.xaxis,
                views.xanchor, views.qvel, self.obstacle_force_n, self.geom_force_n,
                self.obstacle_energy_j, obstacles.velocity_m_s, self._warning_counts)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    def reset(self, scenario: Scenario) -> None:
        """Put the arm at rest in the scenario's start pose and place target and obstacles."""
        if len(scenario.obstacles) > self.n_obstacle_slots:
            raise ValueError(
                f"scenario has {len(scenario.obstacles)} obstacles, scene has "
                f"{self.n_obstacle_slots} slots"
            )
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        data.qpos[:] = scenario.start_q_rad
        self.target_m = np.array(scenario.target_m, dtype=float)
        data.mocap_pos[self._target_mocap] = self.target_m
        for i, mocap in enumerate(self._obstacle_mocap):
            geom = self._obstacle_geom[i]
            if i < len(scenario.obstacles):
                sphere = scenario.obstacles[i]
                data.mocap_pos[mocap] = sphere.center_m
                model.geom_size[geom, 0] = sphere.radius_m
                model.geom_rgba[geom] = stiffness_rgba(sphere.stiffness_n_per_m)
            else:
                data.mocap_pos[mocap] = (0.0, 0.0, -1.0)
                model.geom_rgba[geom, 3] = 0.0
        self.obstacles = ObstacleSet.from_spheres(scenario.obstacles)
        self._entries = scenario.obstacle_entries
        self._rest_centers_m = self.obstacles.center_m.copy()
        entries = scenario.obstacle_entries
        self.entry_arguments = (
            np.array([e.start_m for e in entries], dtype=float).reshape(-1, 3),
            self._rest_centers_m, np.array([e.speed_m_s for e in entries], dtype=float),
            np.array([e.start_s for e in entries], dtype=float), self.obstacles.center_m,
            self.obstacles.velocity_m_s, data.mocap_pos,
            np.array(self._obstacle_mocap[:len(entries)], dtype=np.int64))
        self.obstacle_force_n = np.zeros((len(scenario.obstacles), 3))  # F_k of the last step
        self.obstacle_energy_j = np.zeros(len(scenario.obstacles))  # their springs' energy
        self.geom_force_n[:] = 0.0
        self._no_force = [0.0] * len(scenario.obstacles)
        self.native_arguments = self._native_arrays()
        self.move_obstacles(0.0)
        mujoco.mj_step1(model, data)

    @property
    def moving_obstacles(self) -> bool:
        """Whether this episode's obstacles enter (Scenario.obstacle_entries)."""
        return bool(self._entries)

    def move_obstacles(self, time_s: float) -> None:
        """Put entering obstacles where they are at ``time_s`` into the episode, with their
        velocity (the contact's damping is relative to it); the mocap bodies follow."""
        if self._entries:
            move_entering(time_s, *self.entry_arguments)

    def obstacle_motion(self, time_s: float) -> np.ndarray:
        """(n_obstacles, 4): each obstacle's way still to go to its rest point [m] and the time
        until it sets off [s] (0 once it has, and for one that does not enter)."""
        motion = np.zeros((self.obstacles.radius_m.size, 4))
        motion[:, :3] = self._rest_centers_m - self.obstacles.center_m
        for k, entry in enumerate(self._entries):
            motion[k, 3] = max(entry.start_s - time_s, 0.0)
        return motion

    def set_target(self, target_m: np.ndarray) -> None:
        """Move the target (its marker too) within an episode."""
        self.target_m = np.array(target_m, dtype=float)
        self.data.mocap_pos[self._target_mocap] = self.target_m

    def set_state(self, qpos_rad: np.ndarray, qvel_rad_s: np.ndarray) -> None:
        """Put the arm in a given state (target and obstacles stay); kinematics refreshed."""
        self.data.qpos[:] = qpos_rad
        self.data.qvel[:] = qvel_rad_s
        mujoco.mj_step1(self.model, self.data)

    def hand_contact_force_n(self) -> np.ndarray:
        """The obstacles' force on the hand and fingers at the last step (3,) [N]."""
        return self.geom_force_n[self.hand_rows].sum(axis=0)

    def integration_state(self) -> np.ndarray:
        """Everything MuJoCo integrates from (time, qpos, qvel, warm start, ...), a copy."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def restore_integration_state(self, state: np.ndarray) -> None:
        """Go back to an :meth:`integration_state` of the current scenario; kinematics
        refreshed."""
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_step1(self.model, self.data)

    def step(self, motor_torque_nm: np.ndarray) -> StepResult:
        """Command the motors, add the obstacles' reaction and advance one time step."""
        if self.native:
            force, stable = native_step(motor_torque_nm, *self.native_arguments)
        else:
            model, data = self.model, self.data
            self._ctrl[:] = motor_torque_nm
            self._qfrc_applied[:] = 0.0
            force = apply_obstacle_forces(self.views, self.contact_geoms, self.obstacles,
                                          self._qfrc_applied, self.obstacle_force_n,
                                          self.geom_force_n, self.obstacle_energy_j)
            mujoco.mj_step2(model, data)
            mujoco.mj_step1(model, data)
            stable = stable_state(self._warning_counts, self.views.qvel)
        unstable, reason = (False, "") if stable else (True, self.instability_reason())
        per_obstacle = np.sqrt((self.obstacle_force_n**2).sum(axis=1)).tolist() if force else \
            list(self._no_force)
        return StepResult(force, unstable, reason, per_obstacle)

    def instability_reason(self) -> str:
        """Why :func:`stable_state` failed after the last step."""
        bad = [mujoco.mjtWarning(w).name for w in _INSTABILITY_WARNINGS
               if self._warning_counts[w] > 0]
        if bad:
            return f"MuJoCo warning {', '.join(bad)}"
        return f"joint speed not finite or above {UNSTABLE_SPEED_RAD_S} rad/s"
