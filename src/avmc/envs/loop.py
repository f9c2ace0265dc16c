"""The closed loop compiled: ReachEnv's physics steps under a gain law, many in one numba call.

A gain law maps the observation to an action, each component

    a_k = clip(c_k0 + sum_j c_kj s_j, -1, 1)

with the features s_j of ``LAW_FEATURES`` (scaled to about [-0.5, 0.5]); constant gains are the
law with no features. :func:`run_law_steps` plays such a law for a run of physics steps, each
the operations of ``ReachEnv._physics_step`` in the same order (the gains of eq. 3's box, eqs.
2-4, the actuation delay, the entering obstacles, the obstacles' reaction and the physics in one
native call, eq. 5's observation and its extras, eq. 9), writing what an episode trace records;
it stops at an unstable step or where the target jumps (the env does the jump in Python), and
:func:`conclude_step` then finishes that step. ``ReachEnv`` and the Python episode loop
(``evaluation/episode.py``) call the same kernels, so the two routes agree bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from avmc.control.gains import map_from_unit_box
from avmc.control.vmc import vmc_torque
from avmc.envs.observation import observe
from avmc.robot.scene import move_entering, native_step

__all__ = ["DISTANCE_SCALE_M", "LAW_FEATURES", "FORCE_SCALE_N", "SPEED_SCALE_M_S", "RAN", "JUMPED",
           "UNSTABLE", "feature_offsets", "finish_step", "law_action", "run_law_steps",
           "write_extras"]

# A gain law's features, by code (their order here): what each reads of the observation.
LAW_FEATURES = ("distance", "speed", "time", "contact", "fragility")
DISTANCE_SCALE_M = 0.6  # |p_tar - p_E| / 0.6 m - 0.5
SPEED_SCALE_M_S = 1.0  # |pdot_E| / 1 m/s - 0.5
FORCE_SCALE_N = 40.0  # |F_hand| / 40 N - 0.5
# how run_law_steps stopped
RAN, UNSTABLE, JUMPED = 0, 1, 2


@njit(cache=True)
def _norm3(obs, start):  # pragma: no cover - numba
    total = 0.0
    for c in range(3):
        x = np.float64(obs[start + c])
        total += x * x
    return np.sqrt(total)


@njit(cache=True)
def law_action(coefficients, codes, feature_at, obs, action_out):  # pragma: no cover - numba
    """The law's action for ``obs`` into ``action_out`` (float32). ``feature_at``: where each
    feature's numbers start in the observation (the end-effector's error and velocity, the
    time, the contact force, the first obstacle's cost), in the order of LAW_FEATURES."""
    for k in range(coefficients.shape[0]):
        a = coefficients[k, 0]
        for j in range(codes.shape[0]):
            code = codes[j]
            if code == 4:  # log10(cost) / 2 of the first obstacle, already in [-0.5, 0.5]
                s = np.float64(obs[feature_at[4]])
            else:
                if code == 0:
                    x = _norm3(obs, feature_at[0]) / DISTANCE_SCALE_M
                elif code == 1:
                    x = _norm3(obs, feature_at[1]) / SPEED_SCALE_M_S
                elif code == 2:
                    x = np.float64(obs[feature_at[2]])
                else:
                    x = _norm3(obs, feature_at[3]) / FORCE_SCALE_N
                s = min(x, 1.0) - 0.5
            a += coefficients[k, 1 + j] * s
        action_out[k] = min(max(a, -1.0), 1.0)


@njit(cache=True)
def write_extras(obs, at, center, radius, geom_force, hand_rows, torque, time_fraction,
                 costs):  # pragma: no cover - numba
    """The observation's optional numbers after eq. 5 (``at``: where the obstacles, contact
    force, joint torques, time and costs start, -1 where off; ObservationLayout's order)."""
    if at[0] >= 0:  # each slot's centre and radius (zeros for an empty slot)
        slots = at[5]
        for i in range(4 * slots):
            obs[at[0] + i] = 0.0
        for k in range(radius.shape[0]):
            for c in range(3):
                obs[at[0] + 4 * k + c] = center[k, c]
            obs[at[0] + 4 * k + 3] = radius[k]
    if at[1] >= 0:  # the obstacles' force on the hand and fingers
        for c in range(3):
            total = geom_force[hand_rows[0], c]
            for r in range(1, hand_rows.shape[0]):
                total += geom_force[hand_rows[r], c]
            obs[at[1] + c] = total
    if at[2] >= 0:
        for j in range(torque.shape[0]):
            obs[at[2] + j] = torque[j]
    if at[3] >= 0:
        obs[at[3]] = time_fraction
    if at[4] >= 0:
        for i in range(costs.shape[0]):
            obs[at[4] + i] = costs[i]


@njit(cache=True)
def _reward(error, norms, force, per_obstacle, sqrt_cost, settings, terms_out
            ):  # pragma: no cover - numba
    """Eq. 9 (envs/reward.py reads the same terms): the reward, and into ``terms_out`` the
    error, total-torque, task-torque and force terms. ``settings``: (lambda_tau, lambda_F,
    1 to charge the total torque, 1 to weigh each obstacle's force by its cost, 2.0). F^2 is
    pow(F, 2.0) as Python's ``F**2`` is (libm's pow, 1 ulp off F * F on ~0.1 % of values):
    the exponent is read at run time so that LLVM does not fold it into a product.)"""
    lambda_torque, lambda_force = settings[0], settings[1]
    reward_error = -error * error
    torque_total = -lambda_torque * norms[0]
    torque_task = -lambda_torque * norms[1]
    reward_torque = torque_total if settings[2] > 0.0 else torque_task
    if settings[3] > 0.0:
        weighted = 0.0
        for k in range(per_obstacle.shape[0]):
            weighted += sqrt_cost[k] * per_obstacle[k]
        reward_force = -lambda_force * weighted ** settings[4]
    else:
        reward_force = -lambda_force * force ** settings[4]
    terms_out[0], terms_out[1] = reward_error, torque_total
    terms_out[2], terms_out[3] = torque_task, reward_force
    return reward_error + reward_torque + reward_force


@njit(cache=True)
def _advance(box, vmc, delay_line, clock, motion, scene, step_s):  # pragma: no cover - numba
    """Eqs. 2-4 from the gains in ``box``'s values, the delay line, the entering obstacles and
    one physics step (Scene.step); returns (F_rep, stable)."""
    override, coordination = box[7], box[6]
    for i in range(override.shape[0]):
        coordination[i] = override[i]
    position, velocity, jacobian, references, gravity, limit = vmc[:6]
    force_out, weights_out, task_out, torque_out, norms_out = vmc[6:]
    vmc_torque(position, velocity, jacobian, box[4], box[5], coordination, references,
               gravity, limit, force_out, weights_out, task_out, torque_out, norms_out)
    steps = clock[0]
    if motion[0].shape[0] > 0:
        move_entering(steps * step_s, *motion)
    motor = task_out
    if delay_line.shape[0] > 0:  # the torque of delay steps ago goes out, this one joins
        head = clock[4]
        motor = delay_line[head].copy()
        delay_line[head, :] = task_out
        clock[4] = (head + 1) % delay_line.shape[0]
    return native_step(motor, *scene)


@njit(cache=True)
def finish_step(t, vmc, sensor, extras, reward_settings, clock, trace):  # pragma: no cover
    """The end of step ``t``, which the physics has made (its F_rep in the trace): the nodes'
    kinematics, eq. 5 and its extras, |F_k| per obstacle and eq. 9, recorded at ``t``."""
    observations, error_out, force_out, reward_out, terms_out, gains_out, torque_out, \
        per_obstacle = trace
    site_xpos, site_ids, site_chain, xaxis, xanchor, qvel, target = sensor
    position, velocity, jacobian, references = vmc[:4]
    obs = observations[t + 1]
    error = observe(site_xpos, site_ids, site_chain, xaxis, xanchor, qvel, references, target,
                    position, velocity, jacobian, obs)
    at, center, radius, geom_force, hand_rows, costs, obstacle_force, sqrt_cost = extras
    write_extras(obs, at, center, radius, geom_force, hand_rows, vmc[9], clock[0] / clock[3],
                 costs)
    force = force_out[t]
    for k in range(obstacle_force.shape[0]):
        f = obstacle_force[k]
        per_obstacle[k] = (np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) if force
                           else 0.0)
    reward_out[t] = _reward(error, vmc[10], force, per_obstacle, sqrt_cost, reward_settings,
                            terms_out[t])
    error_out[t] = error
    torque_out[t, :] = vmc[9]


@njit(cache=True)
def run_law_steps(law, box, vmc, delay_line, clock, motion, scene, sensor, extras,
                  reward_settings, step_s, trace):  # pragma: no cover - numba
    """Physics steps from ``clock[0]`` (steps done) until ``clock[1]`` (``clock``: steps
    done, the last to make, the one after which the target jumps, the episode's, the delay
    line's head), each recorded at its index in ``trace`` (observations (T + 1, d), error,
    F_rep, reward, terms (T, 4), gains (T, n), torque (T, nv), |F_k| of the last step).
    Returns RAN, UNSTABLE (the step made, not counted or recorded) or JUMPED (the jump's step
    made and counted, its end left to :func:`finish_step` once the target has moved)."""
    coefficients, codes, feature_at, action = law
    observations, force_out, gains_out = trace[0], trace[2], trace[5]
    low, half_span, log_scale, values = box[:4]
    while clock[0] < clock[1]:
        t = clock[0]
        law_action(coefficients, codes, feature_at, observations[t], action)
        map_from_unit_box(action, low, half_span, log_scale, values)
        force, stable = _advance(box, vmc, delay_line, clock, motion, scene, step_s)
        if not stable:
            return UNSTABLE
        clock[0] = t + 1
        force_out[t] = force
        gains_out[t, :] = values
        if clock[0] == clock[2]:
            return JUMPED
        finish_step(t, vmc, sensor, extras, reward_settings, clock, trace)
    return RAN


def feature_offsets(layout) -> np.ndarray:
    """Where law_action reads each feature of LAW_FEATURES in an observation of ``layout`` (an
    ObservationLayout; 0 for one it does not observe)."""
    ee = layout.end_effector
    return np.array([layout.error(ee).start, layout.velocity(ee).start, layout.time.start,
                     layout.contact.start, layout.obstacle_costs.start], dtype=np.int64)
