"""ReachEnv (``avmc/PandaReach-v1``): the Panda reaches a target beside compliant obstacles while
a policy retunes its Virtual Model Control every step.

Observation (eq. 5; layout in :mod:`avmc.envs.observation`), float32, 9k + 3 numbers for k nodes:

===============  ===========================================  ======
index            observation                                  unit
===============  ===========================================  ======
9i + 0..2        position p_i of node i (4, 6, E; E last)     m
9i + 3..5        velocity pdot_i                              m/s
9i + 6..8        r_i - p_i, node i's spring stretch            m
9k + 0..2        target p_tar                                 m
(option)         each obstacle's centre and radius            m
(option)         contact force on the hand (a wrist sensor)   N
(option)         joint torques tau of the last step           N m
(option)         time in the episode t / T                    -
(option)         each obstacle's cost, log10(cost) / 2         -
===============  ===========================================  ======

r_i is node i's reference under ``node_reference`` (``control/references.py``); for E it is
always p_tar, so block E's last three numbers are the task error. 4-6-E: 30 numbers, 6-E 21, E 12.

Action, [-1, 1]^n mapped onto the gain box (``control/gains.py``; Kp, Kd log-uniform by
default), n = 2k + (k - 1):

==========  ==================================  ===============  =========
index       action                              range            unit
==========  ==================================  ===============  =========
0..k-1      stiffness Kp_i of each node         20 - 1500        N/m
k..2k-1     damping Kd_i of each node           2 - 120          N s/m
2k..        coordination alpha, beta (eq. 3)    0 - 1            -
==========  ==================================  ===============  =========

4-6-E: 8 numbers, 6-E 5, E 2. Weights: w4 = alpha(1 - beta), w6 = alpha beta, wE = 1 - alpha.

Reward (eq. 9): R = -|p_E - p_tar|^2 - lambda_tau |tau|^2 - lambda_F F_rep^2, every term in
``info`` (``reward_error``, ``reward_torque``, ``reward_force``); ``torque_term`` says which
torque is charged (``total``: tau of eq. 4, gravity torque included, the literal reading;
``task``: tau_task of eq. 3 only), and ``info`` carries both (``reward_torque_total``,
``reward_torque_task``). F_rep is the sum over obstacles of the magnitude of the net force each
exerts on the arm (``info["obstacle_force_n"]``: |F_k| per obstacle; the vectors are in
``env.scene.obstacle_force_n``; ``robot/contact.py`` says what is counted).

Episodes last ``episode_steps`` (600 = 2.5 s at 240 Hz) and are truncated there; there is no
termination on success. A non-finite action or an unstable simulation terminates the episode
with ``info["invalid_action"]`` or ``info["unstable"]`` set and a finite penalty equal to the
largest possible per-step error-and-torque penalty times the steps left, so that blowing up
never pays.

Version history:

* v1: the readings of eqs. 1 and 9 as settings (``EnvConfig.node_reference``, ``torque_term``),
  the default ``posture-task`` (docs/design-choices.md): link 4 and 6's springs pull to their
  start positions and eq. 9 charges tau_task, so observation block 4 and 6's stretch and the
  reward differ from v0's; F_rep counted once per obstacle; the optional observations of a real
  robot (contact force, joint torques, time) and the fragile family's obstacle costs.
* v0: the paper's task in MuJoCo (this package's first release): every node pulled to p_tar,
  eq. 9 charging the total torque. ``gymnasium.make(ENV_ID, node_reference="shared",
  torque_term="total")`` is v0's task.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from pydantic import ValidationError

from avmc.control.configuration import NodeConfiguration
from avmc.control.gains import VMCGains
from avmc.control.passivity import EnergyTank
from avmc.control.references import NodeReferences
from avmc.control.vmc import NodeKinematics, VirtualModelController, closed_loop_energy
from avmc.envs.config import Disturbances, EnvChoice, EnvConfig
from avmc.envs.loop import (
    INVALID,
    JUMPED,
    UNSTABLE,
    bind,
    feature_offsets,
    finish_step,
    run_law_steps,
    step_bound,
    write_extras,
)
from avmc.envs.observation import ObservationLayout, observe, write_observation
from avmc.envs.reward import HELD_SUMS, ZERO_TERMS, named_terms, step_reward
from avmc.errors import InputError, validation_message
from avmc.robot.contact import apply_obstacle_forces
from avmc.robot.kinematics import DataViews
from avmc.robot.scenario import Scenario, ScenarioDistribution, sample_scenario
from avmc.robot.scene import Scene, default_camera

__all__ = ["compile_kernels", "CROSS_TIME_S", "Disturbances", "EnvConfig", "MAX_ERROR_M",
           "observe", "ReachEnv", "scenario_distribution", "write_observation"]

# Largest end-effector error that counts toward the instability penalty [m] (the arm's reach).
MAX_ERROR_M = 1.9


def scenario_distribution(config: EnvConfig) -> ScenarioDistribution:
    """The scenarios an env with ``config`` draws (robot/scenario.py)."""
    motion, delay = config.motion, config.disturbances.actuation_delay_steps
    return ScenarioDistribution(
        n_obstacles=config.n_obstacles,
        payload_range_kg=config.disturbances.payload_range_kg,
        obstacle_cost_range=config.obstacle_cost_range,
        target_jump_s=motion.target_jump_s,
        target_jump_distance_m=motion.target_jump_distance_m,
        obstacle_entry_distance_m=motion.obstacle_entry_distance_m,
        obstacle_entry_speed_m_s=motion.obstacle_entry_speed_m_s,
        obstacle_entry_start_s=motion.obstacle_entry_start_s,
        delay_steps=delay if delay[1] > 0 else None)


# numbers per obstacle slot in ReachEnv.system_state: centre, radius, velocity, way to go, wait
OBSTACLE_STATE = 11

# eps [s] of the strict energy V + eps dU/dt (stored_energy_j), the default of the certificate
# checks: well below the largest that decreases on every checked state (docs/stability.md)
CROSS_TIME_S = 0.02



def _settings_of(render_mode, config: EnvConfig | None, settings: dict[str, Any]
                 ) -> tuple[str | None, EnvConfig]:
    """ReachEnv's arguments as (render mode, EnvConfig) (its docstring says what it takes)."""
    if isinstance(render_mode, EnvConfig):  # ReachEnv(EnvConfig(...))
        if config is not None:
            raise TypeError("pass one EnvConfig, not two")
        render_mode, config = None, render_mode
    if "nodes" in settings:
        if "configuration" in settings:
            raise InputError("give the node configuration once: configuration= or nodes=")
        settings = dict(settings)
        settings["configuration"] = settings.pop("nodes")
    if config is not None and settings:
        raise TypeError("pass an EnvConfig or settings by name, not both")
    try:
        if config is None and ("family" in settings or "reading" in settings):
            settings = dict(settings)
            config = EnvChoice(family=settings.pop("family", None),
                               reading=settings.pop("reading", None), settings=settings,
                               configuration=settings.pop("configuration", None)).apply()
        return render_mode, (config if config is not None else EnvConfig(**settings))
    except ValidationError as err:
        raise InputError(validation_message(err, "env settings")) from None


# the processes that made a MuJoCo renderer: an EGL context does not survive fork, and a forked
# child's first renderer then hangs for good (Gymnasium's async vector env forks by default)
_RENDERING_PIDS: set[int] = set()


def new_renderer(model: mujoco.MjModel) -> mujoco.Renderer:
    """A 480 x 640 offscreen renderer; RuntimeError, not a hang, in a process forked from one
    that rendered with EGL."""
    pid = os.getpid()
    if (_RENDERING_PIDS and pid not in _RENDERING_PIDS
            and os.environ.get("MUJOCO_GL", "").lower() == "egl"):
        raise RuntimeError("this process was forked from one that rendered with MuJoCo's EGL, "
                           "whose context does not survive fork: start workers with spawn, "
                           "e.g. gymnasium.make_vec(..., vectorization_mode=\"async\", "
                           "vector_kwargs={\"context\": \"spawn\"})")
    renderer = mujoco.Renderer(model, 480, 640)
    _RENDERING_PIDS.add(pid)
    return renderer


# the action dtypes the kernels take as they are; others are converted or refused in step()
KERNEL_DTYPES = frozenset({np.dtype(np.float64), np.dtype(np.float32)})


class ReachEnv(gym.Env):
    """Gymnasium environment ``avmc/PandaReach-v1`` (see module docstring)."""

    # one frame per step: what Gymnasium's RecordVideo plays back in real time (an instance's
    # render_fps is 240 / control_every)
    metadata = {"render_modes": ["rgb_array"], "render_fps": 240}

    def __init__(self, render_mode: str | None = None, config: EnvConfig | None = None,
                 **settings: Any) -> None:
        """An env with ``config`` (also as the first argument), or with the settings given by
        name (``gymnasium.make``): any EnvConfig field, the command line's ``family`` and
        ``reading`` (applied first, the other settings over them, as envs/config.py's
        EnvChoice does), and ``nodes`` for ``configuration`` (the command line's word)."""
        render_mode, self.config = _settings_of(render_mode, config, settings)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: rgb_array")
        self.render_mode = render_mode
        self.configuration = NodeConfiguration.parse(self.config.configuration)
        self.distribution = scenario_distribution(self.config)
        self.scene = Scene(self.config.n_obstacles, self.config.torque_limit)
        self.vmc = VirtualModelController.compile(
            self.scene.model, self.configuration, self.scene.torque_limit_nm
        )
        self.gain_box = self.config.gain_box()
        self.node_references = NodeReferences(self.config.node_reference, self.vmc.site_ids)
        self.references_m = np.zeros((self.configuration.n_nodes, 3))  # r_i, set at reset
        self.tank = (EnergyTank(self.config.tank, self.configuration.n_nodes)
                     if self.config.safety_filter == "tank" else None)
        self.disturbances = self.config.disturbances
        self._noisy = (self.disturbances.position_noise_m > 0
                       or self.disturbances.velocity_noise_m_s > 0)
        self._apply_model_disturbances()
        self._push_step, self._push_force_n = -1, np.zeros(3)
        self._timestep_s = self.scene.timestep_s
        self._jump_step = -1  # the physics step after which the target jumps (-1: never)
        self._delay_line = np.zeros((0, self.scene.model.nv))  # torques on their way
        self._delay_head = 0
        override = self.config.coordination_override
        self._override = np.array(override, dtype=float) if override is not None else None
        k = self.configuration.n_nodes
        self.layout = ObservationLayout(
            k, n_obstacles=self.config.n_obstacles if self.config.obstacle_observation else 0,
            contact_force=self.config.observe_contact_force,
            joint_torques=self.scene.model.nv if self.config.observe_joint_torques else 0,
            episode_time=self.config.observe_time,
            obstacle_cost=self.config.n_obstacles if self.config.observe_obstacle_cost else 0)
        self._extras = self.layout.size > self.layout.core_size
        obs_dim = self.layout.size
        low, high = self.layout.bounds(self.scene.torque_limit_nm,
                                       self.disturbances.position_noise_m,
                                       self.disturbances.velocity_noise_m_s)
        self.observation_space = gym.spaces.Box(low.astype(np.float32),
                                                high.astype(np.float32), (obs_dim,), np.float32)
        # one frame per step, played back in real time (Gymnasium's RecordVideo reads it)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.step_s, 6)}
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.gain_box.action_dim,), np.float32)
        self._action_shape = self.action_space.shape
        self._action64 = np.zeros(self._action_shape)
        limit = self.scene.torque_limit_nm
        self._max_step_penalty = MAX_ERROR_M**2 + self.config.lambda_torque * float(limit @ limit)
        self._ee = k - 1  # the end-effector is the last node
        self._charge_total_torque = self.config.torque_term == "total"
        self._hold = self.config.control_every
        self._report_energy = self.config.report_stored_energy
        self._weighted_force = self.config.obstacle_cost_range is not None
        self.scenario: Scenario | None = None
        self.nodes = NodeKinematics(np.empty((k, 3)), np.empty((k, 3)),
                                    np.empty((3 * k, self.scene.model.nv)))
        # Buffers reused every step: what they hold is valid until the next step.
        self._gain_values = np.empty(self.gain_box.action_dim)
        self._gains = self.gain_box.split(self._gain_values)
        self._out = self.vmc.new_output()
        self.last_gains: VMCGains | None = None
        self.last_torque_nm = np.zeros(self.scene.model.nv)
        self._steps = 0
        self._ended_by: str | None = None  # why the episode was aborted, until reset()
        self.error_m = float("nan")
        self._last_obs = np.zeros(obs_dim, dtype=np.float32)
        self._renderer: mujoco.Renderer | None = None
        self._energy_scratch: mujoco.MjData | None = None
        self._init_loop(obs_dim)

    def _init_loop(self, obs_dim: int) -> None:
        """The compiled loop's own arrays (envs/loop.py): where the extras go, the episode's
        trace, the settings and the clock."""
        layout = self.layout
        self._extras_at = np.array([  # where write_extras puts each (-1: not observed)
            layout.obstacles.start if layout.n_obstacles else -1,
            layout.contact.start if layout.contact_force else -1,
            layout.torques.start if layout.joint_torques else -1,
            layout.time.start if layout.episode_time else -1,
            layout.obstacle_costs.start if layout.obstacle_cost else -1,
            layout.n_obstacles], dtype=np.int64)
        self._observed_costs, self._sqrt_cost = np.zeros(0), np.zeros(0)
        steps, nv = self.config.episode_steps, self.scene.model.nv
        self._trace = (np.zeros((steps + 1, obs_dim), np.float32), np.zeros(steps),
                       np.zeros(steps), np.zeros(steps), np.zeros((steps, 4)),
                       np.zeros((steps, self.gain_box.action_dim)), np.zeros((steps, nv)),
                       np.zeros(0))
        self._loop_settings = np.array([  # F^2 as pow(F, 2.0), the Python reward's
            self.config.lambda_torque, self.config.lambda_force, float(self._charge_total_torque),
            float(self._weighted_force), 2.0, self._timestep_s])
        self._clock = np.array([0, 0, -1, steps, 0], np.int64)  # as play_law's
        self._terms = np.zeros(4)  # eq. 9's terms of the Python composition's step
        self._bound_for: tuple | None = None  # what the loop was bound for (None: not bound)
        self._compiled = (self.tank is None and not self._noisy and self._hold == 1
                          and self.disturbances.push_impulse_n_s <= 0 and not self._report_energy)

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: ``options={"scenario": Scenario}`` fixes it, else one is sampled."""
        super().reset(seed=seed)
        unknown = sorted(set(options or {}) - {"scenario"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {', '.join(unknown)}; allowed: scenario")
        scenario = (options or {}).get("scenario")
        if scenario is None:
            scenario = sample_scenario(self.distribution, self.np_random)
        self.scenario = scenario
        self._ended_by = None
        self._set_payload(self.disturbances.payload_kg + scenario.payload_kg)
        self.scene.reset(scenario)
        self._episode_constants()
        self.references_m = self.node_references.at_reset(self.scene.model, self.scene.data,
                                                          self.scene.target_m)
        self._steps = 0
        self._jump_step = self._jump_step_of(scenario)
        self._delay_line = np.zeros((scenario.delay_steps, self.scene.model.nv))
        self._delay_head = 0
        self.last_gains = None
        self.last_torque_nm = np.zeros(self.scene.model.nv)
        if self.tank is not None:
            self.tank.reset()
        if self.disturbances.push_impulse_n_s > 0:
            rng = self.np_random
            dt = self.scene.timestep_s
            self._push_step = int(rng.uniform(0.2, 2.0) / dt)
            angle = rng.uniform(0.0, 2.0 * np.pi)
            force = self.disturbances.push_impulse_n_s / dt
            self._push_force_n = np.array([np.cos(angle), np.sin(angle), 0.0]) * force
        obs = self._observe()
        return obs, {"error_m": self.error_m}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (gains and coordination weights in [-1, 1], the action layout of
        :attr:`gain_box`) for ``control_every`` physics steps: (observation, eq. 9's reward,
        terminated, truncated, info). A non-finite action ends the episode (info "abort")."""
        if self.scenario is None:
            raise RuntimeError("call reset() before step()")
        if self._ended_by is not None:
            raise RuntimeError(f"the episode ended ({self._ended_by}): call reset() before "
                               f"step()")
        action = np.asarray(action)
        if action.dtype not in KERNEL_DTYPES:  # a set: 75 ns a step, not a tuple's 360
            if action.dtype.kind not in "fiu":  # complex, str, bool, object
                raise ValueError(f"action must hold real numbers, got dtype {action.dtype}")
            action = action.astype(np.float64)  # float16, integers
        if action.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {action.shape}")
        if self._compiled and self._steps < self.config.episode_steps and self.scene.native:
            return self._compiled_step(action)
        if not self.gain_box.fill(action, self._gain_values):
            return self._abort("invalid_action", "non-finite action")
        result = self._physics_step() if self._hold == 1 else self._held_steps(action)
        if self._report_energy and not result[2]:  # not after an abort
            tank = self.tank.energy_j if self.tank is not None else 0.0
            result[4]["stored_energy_j"] = self.stored_energy_j(cross_time_s=CROSS_TIME_S) + tank
        return result

    def _held_steps(self, action: np.ndarray):
        """``control_every`` physics steps with the same action: rewards summed, F_rep its
        largest, the rest of the last step's."""
        total, summed = 0.0, dict.fromkeys(HELD_SUMS, 0.0)
        peak, per_obstacle, refused, jumped = 0.0, None, 0.0, False
        for sub in range(self._hold):
            if sub:  # the passivity filter changed the gains of the step before in place
                self.gain_box.fill(action, self._gain_values)
            obs, reward, terminated, truncated, info = self._physics_step()
            total += reward
            if terminated:
                return obs, total, True, False, info
            for key in HELD_SUMS:
                summed[key] += info[key]
            peak = max(peak, info["force_rep_n"])
            forces = info["obstacle_force_n"]
            per_obstacle = forces if per_obstacle is None else [max(a, b) for a, b in
                                                                zip(per_obstacle, forces,
                                                                    strict=True)]
            refused += info.get("filter_refused_j", 0.0)
            jumped = jumped or info.get("target_jumped", False)
            if truncated:
                break
        info.update(summed, force_rep_n=peak, obstacle_force_n=per_obstacle)
        if jumped:
            info["target_jumped"] = True
        if self.tank is not None:
            info["filter_refused_j"] = refused
        return obs, total, False, truncated, info

    def _physics_step(self):
        """One 1/240 s step with the gains in ``self._gains`` (eqs. 2-4, 9)."""
        gains, out = self._gains, self._out
        if self._override is not None:
            gains.coordination[:] = self._override
        filter_active, refused = False, 0.0
        if self.tank is not None:
            filter_active, refused = self.tank.filter(
                gains, self.nodes.position_m, self.nodes.velocity_m_s, self.references_m,
                self.scene.timestep_s)
        self.vmc.torque(
            self.nodes, gains, self.references_m, self.scene.views.qfrc_gravcomp, out
        )
        pushing = self._steps == self._push_step
        if pushing:
            self.scene.data.xfrc_applied[self._hand, :3] = self._push_force_n
        if self.scene.moving_obstacles:
            self.scene.move_obstacles(self._steps * self._timestep_s)
        motor_torque = (out.task_torque_nm if not self._delay_line.shape[0]
                        else self._delayed(out.task_torque_nm))
        result = self.scene.step(motor_torque)
        if pushing:
            self.scene.data.xfrc_applied[self._hand, :3] = 0.0
        self.last_gains, self.last_torque_nm = gains, out.torque_nm
        if result.unstable:
            return self._abort("unstable", result.reason)
        self._steps += 1
        jumped = self._steps == self._jump_step
        if jumped:  # the step's end seen by the old task, then the new target
            before_jump = self._observe()  # a fresh array: the next one is another
            self._jump_target()
        obs = self._observe()
        error = self.error_m
        terms = self._terms  # eq. 9 with the episode's sqrt(c_k), as the compiled step
        reward = step_reward(error, out.squared_norms, result.force_rep_n,
                             np.array(result.obstacle_force_n), self._sqrt_cost,
                             self._loop_settings, terms)
        info = {
            "error_m": error,
            "force_rep_n": result.force_rep_n,
            "obstacle_force_n": result.obstacle_force_n,  # |F_k| of each obstacle
            **named_terms(terms, self._charge_total_torque),  # eq. 9's (envs/reward.py)
            "unstable": False,
            "invalid_action": False,
        }
        if jumped:
            info["target_jumped"] = True  # the error and reward are to the new target
            # o' of the task that ended: a cost-to-go cut at the jump bootstraps from it
            info["observation_before_jump"] = before_jump
        if self.tank is not None:
            info["tank_energy_j"] = self.tank.energy_j
            info["filter_active"] = filter_active
            info["filter_refused_j"] = refused
        truncated = self._steps >= self.config.episode_steps
        return obs, reward, False, truncated, info

    def set_state(self, qpos_rad: np.ndarray, qvel_rad_s: np.ndarray) -> np.ndarray:
        """Move the arm to a state within the current episode; returns its observation."""
        if self.scenario is None:
            raise RuntimeError("call reset() before set_state()")
        self.scene.set_state(qpos_rad, qvel_rad_s)
        return self._observe()

    def snapshot(self) -> dict:
        """Everything the episode in flight depends on (picklable), for :meth:`restore`:
        a training checkpoint saves it so that a resumed run goes on mid-episode."""
        if self.scenario is None:
            raise RuntimeError("call reset() before snapshot()")
        return {
            "scenario": self.scenario,
            "physics": self.scene.integration_state(),
            "references_m": self.references_m.copy(),
            "steps": self._steps,
            "tank": self.tank.snapshot() if self.tank is not None else None,
            "push": (self._push_step, self._push_force_n.copy()),
            "rng": self.np_random.bit_generator.state,
            "nodes": (self.nodes.position_m.copy(), self.nodes.velocity_m_s.copy()),
            "error_m": self.error_m,
            "last_obs": self._last_obs.copy(),
            "delay": (self._delay_line.copy(), self._delay_head),
        }

    def restore(self, snapshot: dict) -> None:
        """Continue the episode of a :meth:`snapshot` (of an env with the same settings)."""
        self.scenario = snapshot["scenario"]
        self._ended_by = None
        self._set_payload(self.disturbances.payload_kg + self.scenario.payload_kg)
        self.scene.reset(self.scenario)
        self._episode_constants()
        self.scene.restore_integration_state(snapshot["physics"])
        self.references_m = snapshot["references_m"].copy()
        self._steps = snapshot["steps"]
        self._jump_step = self._jump_step_of(self.scenario)
        if 0 < self._jump_step <= self._steps:
            self.scene.set_target(np.asarray(self.scenario.second_target_m))
        # where the last step left the entering obstacles (moved before each step)
        self.scene.move_obstacles(max(self._steps - 1, 0) * self._timestep_s)
        line, self._delay_head = snapshot.get(
            "delay", (np.zeros((0, self.scene.model.nv)), 0))
        self._delay_line = line.copy()
        if self.tank is not None:
            self.tank.restore(snapshot["tank"])
        self._push_step, force = snapshot["push"]
        self._push_force_n = force.copy()
        self._observe()  # Jacobians of the restored state; then the measured values as saved
        self.nodes.position_m[:], self.nodes.velocity_m_s[:] = snapshot["nodes"]
        self.np_random.bit_generator.state = snapshot["rng"]
        self.error_m = snapshot["error_m"]
        self._last_obs = snapshot["last_obs"].copy()

    # ------------------------------------------------------------------ copy and pickle
    def __getstate__(self) -> dict:
        """What a copy needs: the settings, and the episode in flight (:meth:`snapshot`); the
        MuJoCo model and data, the compiled controller and the renderer are rebuilt."""
        return {"config": self.config, "render_mode": self.render_mode,
                "episode": self.snapshot() if self.scenario is not None else None,
                "rng": self._np_random.bit_generator.state if self._np_random is not None
                else None,
                "last": (self.last_gains, self.last_torque_nm.copy())}

    def __setstate__(self, state: dict) -> None:
        self.__init__(render_mode=state["render_mode"], config=state["config"])
        if state["rng"] is not None:
            self._np_random, _ = gym.utils.seeding.np_random(0)
            self._np_random.bit_generator.state = state["rng"]
        if state["episode"] is not None:
            self.restore(state["episode"])
        self.last_gains, self.last_torque_nm = state["last"]

    def stored_energy_j(self, gains: VMCGains | None = None,
                        state: tuple[np.ndarray, np.ndarray] | None = None,
                        cross_time_s: float = 0.0) -> float:
        """The closed loop's stored energy [J] under ``gains`` (default: the last applied), now
        or at ``state`` = (qpos, qvel) of this episode (evaluated on a scratch copy): the arm's
        kinetic energy, the weighted virtual springs (eq. 1, each node to its reference), the
        obstacles' penalty springs and a payload's potential energy (the one weight gravity
        compensation leaves, m g z of the hand's centre of mass; 0 without a payload). The
        rest of gravity is compensated, so it stores nothing; with constant gains and no
        saturation the virtual dampers and the joint friction can only remove energy (the
        physical Lyapunov candidate, rl/certificate.py).

        ``cross_time_s`` = eps > 0 adds the cross term eps dU/dt = eps sum_i w_i Kp_i
        (p_i - r_i) . pdot_i of the virtual springs' potential U: the classic strict Lyapunov
        function of PD control with gravity compensation (Koditschek 1984), whose change
        -eps |grad U|^2_{M^-1} also decreases at rest off the goal."""
        gains = gains if gains is not None else self.last_gains
        if gains is None:
            raise RuntimeError("no gains yet: step() once or pass gains")
        model, data, views = self.scene.model, self.scene.data, self.scene.views
        if state is not None:
            if self._energy_scratch is None:
                self._energy_scratch = mujoco.MjData(model)
            data = self._energy_scratch
            data.qpos[:], data.qvel[:] = state
            mujoco.mj_forward(model, data)
            views = DataViews.of(data)
        m_qdot = np.empty(model.nv)
        mujoco.mj_mulM(model, data, m_qdot, data.qvel)
        weights = self.configuration.weights(gains.coordination)
        positions = data.site_xpos[self.vmc.site_ids]
        obstacles = np.zeros(self.scene.obstacles.radius_m.size)
        apply_obstacle_forces(views, self.scene.contact_geoms, self.scene.obstacles,
                              np.zeros(model.nv), energy_out=obstacles)
        velocities = (self.vmc.node_kinematics(model, data).velocity_m_s
                      if cross_time_s else None)
        payload_j = -self.payload_kg * float(model.opt.gravity @ data.xipos[self._hand])
        return closed_loop_energy(0.5 * data.qvel @ m_qdot, weights, gains.stiffness_n_per_m,
                                  self.references_m, positions, obstacles.sum(), cross_time_s,
                                  velocities) + payload_j

    def render(self) -> np.ndarray | None:
        """The scene from the default camera as a 480 x 640 RGB array (``render_mode=
        "rgb_array"``; None, with Gymnasium's warning, without a render mode)."""
        if self.render_mode != "rgb_array":
            gym.logger.warn("render() was called without a render mode: make the env with "
                            'render_mode="rgb_array"')
            return None
        if self._renderer is None:
            self._renderer = new_renderer(self.scene.model)
        self._renderer.update_scene(self.scene.data, default_camera())
        return self._renderer.render()

    def close(self) -> None:
        """Release the offscreen renderer, if one was made."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ the compiled loop
    @property
    def runs_compiled(self) -> bool:
        """Whether :meth:`play_law` runs compiled (envs/loop.py): the native step, none of
        what the kernels leave to Python (the energy tank, sensor noise, a push, the stored
        energy in info) and one physics step per env step."""
        return self._compiled and self.scene.native

    def _loop_groups(self) -> tuple:
        """The arrays the compiled loop reads and writes, grouped as envs/loop.py's LAYOUT
        lists them, for the episode as it stands."""
        scene, views, out, nodes, gains = self.scene, self.scene.views, self._out, self.nodes, \
            self._gains
        box = (*self.gain_box.unit_map, self._gain_values, gains.stiffness_n_per_m,
               gains.damping_n_s_per_m, gains.coordination,
               self._override if self._override is not None else np.zeros(0))
        vmc = (nodes.position_m, nodes.velocity_m_s, nodes.jacobian, self.references_m,
               views.qfrc_gravcomp, self.vmc.torque_limit_nm, out.node_force_n, out.weights,
               out.task_torque_nm, out.torque_nm, out.squared_norms)
        sensor = (views.site_xpos, self.vmc.site_ids, self.vmc.site_chain, views.xaxis,
                  views.xanchor, views.qvel, scene.target_m)
        extras = (self._extras_at, scene.obstacles.center_m, scene.obstacles.radius_m,
                  scene.geom_force_n, scene.hand_rows, self._observed_costs,
                  scene.obstacle_force_n, self._sqrt_cost)
        return (box, vmc, self._delay_line, scene.entry_arguments, scene.native_arguments,
                sensor, extras, self._loop_settings, self._trace)

    def _bind(self) -> None:
        """Bind the compiled loop to the episode's arrays (envs/loop.py's ``bind``)."""
        groups = self._loop_groups()
        self._table, self._shapes = bind(groups)
        self._bound = groups  # alive while bound
        self._bound_for = (self.references_m, self.scene.target_m, self.scene.native_arguments)

    def _bound_now(self) -> bool:
        """Whether the bound arrays are still the episode's (a reset, a restore or a jump
        replaces some: then bind again)."""
        if self._bound_for is None:
            return False
        references, target, scene = self._bound_for
        return (references is self.references_m and target is self.scene.target_m
                and scene is self.scene.native_arguments)

    def play_law(self, coefficients: np.ndarray, codes: np.ndarray
                 ) -> tuple[tuple[np.ndarray, ...], bool, list[int]]:
        """Play the rest of the episode under a gain law (envs/loop.py) in compiled calls;
        returns the trace of the steps made (observations from the current one on, error,
        F_rep, reward, eq. 9's terms, gains, torque: copies), whether it ended unstable and
        the steps after which the target jumped. Needs :attr:`runs_compiled`; the env is left
        as its own steps would leave it."""
        if not self.runs_compiled:
            raise RuntimeError("this env's steps need Python (see runs_compiled)")
        if self.scenario is None or self._ended_by is not None:
            raise RuntimeError("call reset() before play_law()" if self.scenario is None else
                               f"the episode ended ({self._ended_by}): call reset() first")
        n = self.config.episode_steps
        if self._steps >= n:
            raise RuntimeError(f"the episode is at its time limit ({n} steps): call reset()")
        law = (np.ascontiguousarray(coefficients, dtype=float), np.asarray(codes, np.int64),
               feature_offsets(self.layout))
        clock = np.array([self._steps, n, self._jump_step, n, self._delay_head], np.int64)
        start, jumps = self._steps, []
        self._trace[0][start] = self._last_obs
        self.last_gains = self._gains
        while True:
            if not self._bound_now():
                self._bind()
            status = run_law_steps(self._table, self._shapes, *law, clock)
            self._steps, self._delay_head = int(clock[0]), int(clock[4])
            self.last_torque_nm = self._out.torque_nm
            if status != JUMPED:
                break
            jumps.append(self._steps - 1)
            self._jump_target()  # then the step's end to the new target, as _physics_step
            self._bind()
            finish_step(self._table, self._shapes, clock)
        t = self._steps - 1
        if t >= start:
            self.error_m = float(self._trace[1][t])
            self._last_obs = self._trace[0][t + 1].copy()
        made = t + 1
        if status == UNSTABLE:
            obs, penalty, _, _, _ = self._abort("unstable", self.scene.instability_reason())
            observations, error, force, reward, terms, gains, torque = self._trace[:7]
            observations[made + 1], error[made], force[made] = obs, self.error_m, 0.0
            reward[made], terms[made], gains[made] = penalty, 0.0, self._gain_values
            torque[made] = self._out.torque_nm
            made += 1
        trace = tuple(a[start:made].copy() for a in self._trace[1:7])
        return (self._trace[0][start:made + 1].copy(), *trace), status == UNSTABLE, jumps

    def _compiled_step(self, action: np.ndarray):
        """:meth:`_physics_step` for an action in one compiled call (envs/loop.py), the same
        operations in the same order."""
        if not self._bound_now():
            self._bind()
        t, clock = self._steps, self._clock
        action64 = self._action64  # float32 actions too: the same gains, one compiled kernel
        action64[:] = action
        status, reward, error, force, self._delay_head = step_bound(
            self._table, self._shapes, clock, action64, t, self._jump_step, self._delay_head)
        if status == INVALID:
            return self._abort("invalid_action", "non-finite action")
        self.last_gains, self.last_torque_nm = self._gains, self._out.torque_nm
        if status == UNSTABLE:
            return self._abort("unstable", self.scene.instability_reason())
        self._steps = t + 1
        if status == JUMPED:  # the step's end seen by the old task, then the new target
            before_jump = self._observe()
            self._jump_target()
            self._bind()
            reward, error = finish_step(self._table, self._shapes, clock)
        obs = self._trace[0][t + 1].copy()
        self.error_m, self._last_obs = error, obs
        info = {
            "error_m": error,
            "force_rep_n": force,
            "obstacle_force_n": self._trace[7].tolist(),
            **named_terms(self._trace[4][t], self._charge_total_torque),
            "unstable": False,
            "invalid_action": False,
        }
        if status == JUMPED:
            info["target_jumped"] = True
            info["observation_before_jump"] = before_jump
        return obs, reward, False, self._steps >= self.config.episode_steps, info

    # ------------------------------------------------------------------ helpers
    @property
    def controller(self) -> VirtualModelController:
        """The VMC law (older name of :attr:`vmc`)."""
        return self.vmc

    @property
    def last_gain_values(self) -> np.ndarray | None:
        """The last step's gains in the action's layout (Kp..., Kd..., coordination) in SI
        units: the env's own buffer (valid until the next step) when ``last_gains`` is a view
        of it, else a new array; None before the first step of an episode."""
        gains = self.last_gains
        if gains is None:
            return None
        if gains is self._gains:
            return self._gain_values
        return np.concatenate([gains.stiffness_n_per_m, gains.damping_n_s_per_m,
                               gains.coordination])

    @property
    def elapsed_steps(self) -> int:
        """Physics steps since the reset."""
        return self._steps

    @property
    def max_episode_steps(self) -> int:
        """The env steps of a whole episode: ``episode_steps`` physics steps held
        ``control_every`` at a time (the env truncates there itself)."""
        return -(-self.config.episode_steps // self.config.control_every)

    @property
    def step_s(self) -> float:
        """The duration of one env.step [s]: ``control_every`` physics steps."""
        return self.scene.timestep_s * self.config.control_every

    def _observe(self) -> np.ndarray:
        """Refresh node kinematics and the end-effector error; return the observation (eq. 5).

        ``self.nodes`` is updated in place: it is valid until the next step.
        """
        views, c, nodes = self.scene.views, self.vmc, self.nodes
        obs = np.empty(self.observation_space.shape[0], dtype=np.float32)
        self.error_m = observe(
            views.site_xpos, c.site_ids, c.site_chain, views.xaxis, views.xanchor, views.qvel,
            self.references_m, self.scene.target_m, nodes.position_m, nodes.velocity_m_s,
            nodes.jacobian, obs,
        )
        if self._noisy:
            self._add_sensor_noise(obs)
        if self._extras:
            self._observe_extras(obs)
        self._last_obs = obs
        return obs

    def _observe_extras(self, obs: np.ndarray) -> None:
        """The optional observations after eq. 5 (ObservationLayout has their order)."""
        scene = self.scene
        write_extras(obs, self._extras_at, scene.obstacles.center_m, scene.obstacles.radius_m,
                     scene.geom_force_n, scene.hand_rows, self.last_torque_nm,
                     self._steps / self.config.episode_steps, self._observed_costs)

    def _episode_constants(self) -> None:
        """What the episode's obstacles fix for its steps: the observed costs and sqrt(c_k)."""
        cost_scale = self.scene.obstacles.cost_scale
        costs = np.ones(self.layout.obstacle_cost)
        if costs.size:
            costs[: cost_scale.size] = cost_scale
        self._observed_costs = 0.5 * np.log10(costs)
        self._sqrt_cost = np.sqrt(cost_scale)
        self._trace = (*self._trace[:7], np.zeros(cost_scale.size))  # |F_k| of a step
        self._bound_for = None  # the episode's arrays are new: the loop binds again

    @property
    def system_state_size(self) -> int:
        """Length of :meth:`system_state`."""
        longest_delay = self.disturbances.actuation_delay_steps[1]
        return OBSTACLE_STATE * self.config.n_obstacles + longest_delay * self.scene.model.nv + 1

    def system_state(self) -> np.ndarray:
        """What the closed loop's next states depend on beyond eq. 5's observation (the
        certificate's critic reads it, rl/lyapunov.py): per obstacle slot its centre and
        radius [m], velocity [m/s], way to its rest point [m] and time until it sets off [s]
        (zeros for an empty slot); the torques on their way through the actuation delay, the
        next to be applied first, in units of the torque limit (zero rows pad to the longest
        delay the config draws); the payload [kg]."""
        state = np.zeros(self.system_state_size)
        obstacles, n = self.scene.obstacles, self.scene.obstacles.radius_m.size
        per_slot = state[:OBSTACLE_STATE * self.config.n_obstacles].reshape(-1, OBSTACLE_STATE)
        per_slot[:n, :3], per_slot[:n, 3] = obstacles.center_m, obstacles.radius_m
        per_slot[:n, 4:7] = obstacles.velocity_m_s
        per_slot[:n, 7:] = self.scene.obstacle_motion(self._steps * self._timestep_s)
        line, head = self._delay_line, self._delay_head
        if line.shape[0] > self.disturbances.actuation_delay_steps[1]:
            raise ValueError(f"the scenario's delay of {line.shape[0]} steps is longer than "
                             f"the config's longest, {self.disturbances.actuation_delay_steps[1]}"
                             f": system_state has no room for its torques")
        if line.shape[0]:
            flight = np.roll(line, -head, axis=0) / self.scene.torque_limit_nm
            start = OBSTACLE_STATE * self.config.n_obstacles
            state[start:start + flight.size] = flight.ravel()
        state[-1] = self.payload_kg
        return state

    def _jump_step_of(self, scenario: Scenario) -> int:
        """The physics step after which ``scenario``'s target jumps (-1: it does not)."""
        if scenario.second_target_m is None:
            return -1
        return max(1, round(scenario.target_jump_s / self._timestep_s))

    def _delayed(self, task_torque_nm: np.ndarray) -> np.ndarray:
        """The torque computed ``delay_steps`` steps ago (zero before that); this step's joins
        the line (Disturbances.actuation_delay_steps)."""
        line, head = self._delay_line, self._delay_head
        applied = line[head].copy()
        line[head] = task_torque_nm
        self._delay_head = (head + 1) % line.shape[0]
        return applied

    def _jump_target(self) -> None:
        """The scenario's target jump: the target and the springs' references move (a node
        sprung to its own posture keeps it)."""
        scene = self.scene
        scene.set_target(np.asarray(self.scenario.second_target_m))
        self.references_m = self.node_references.after_target_change(
            scene.model, scene.data, scene.target_m, self.references_m)

    def _apply_model_disturbances(self) -> None:
        model, d = self.scene.model, self.disturbances
        self._hand = model.body("hand").id
        self._hand_mass_kg = float(model.body_mass[self._hand])
        self.payload_kg = 0.0
        self._set_payload(d.payload_kg)
        if d.joint_friction_nm > 0:
            model.dof_frictionloss[:] = d.joint_friction_nm

    def _set_payload(self, payload_kg: float) -> None:
        """An uncompensated mass on the hand: gravity compensation covers the hand alone."""
        model, mass = self.scene.model, self._hand_mass_kg
        model.body_mass[self._hand] = mass + payload_kg
        model.body_gravcomp[self._hand] = mass / (mass + payload_kg)
        self.payload_kg = payload_kg

    def _add_sensor_noise(self, obs: np.ndarray) -> None:
        """Noisy node positions and velocities for the controller and the observation."""
        rng, d, nodes = self.np_random, self.disturbances, self.nodes
        k = self.configuration.n_nodes
        nodes.position_m += rng.normal(0.0, d.position_noise_m, (k, 3))
        nodes.velocity_m_s += rng.normal(0.0, d.velocity_noise_m_s, (k, 3))
        write_observation(nodes.position_m, nodes.velocity_m_s, self.references_m,
                          self.scene.target_m, obs)

    def _abort(self, flag: str, reason: str) -> tuple[np.ndarray, float, bool, bool, dict]:
        """End the episode with a finite penalty and a flag; the observation stays finite."""
        steps_left = max(self.config.episode_steps - self._steps, 1)
        penalty = -self._max_step_penalty * steps_left
        self._steps += 1
        self._ended_by = reason
        obs = np.nan_to_num(self._last_obs, nan=0.0, posinf=0.0, neginf=0.0)
        info = {
            "error_m": self.error_m,
            "force_rep_n": 0.0,
            "obstacle_force_n": [0.0] * self.config.n_obstacles,
            **ZERO_TERMS,
            "penalty": penalty,
            "unstable": flag == "unstable",
            "invalid_action": flag == "invalid_action",
            "reason": reason,
        }
        return obs, penalty, True, False, info


def compile_kernels() -> None:
    """Compile the env's numba kernels, and cache them beside the sources: a step of each
    route (compiled, Python) and a compiled episode. ``make install`` runs it once, so that
    no later process pays the cold compile (~20 s for the compiled loop here)."""
    env = ReachEnv(family="dynamic")  # a delay line and entering obstacles: every branch
    env.reset(seed=0)
    if env.runs_compiled:  # (not without the native library)
        env.play_law(np.zeros((env.action_space.shape[0], 1)), np.zeros(0, dtype=np.int64))
    for native in {env.scene.native, False}:
        env.scene.native = native
        env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape[0], dtype=np.float32))
