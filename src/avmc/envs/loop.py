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
from numba import carray, njit, types
from numba.extending import intrinsic

from avmc.control.gains import map_from_unit_box
from avmc.control.vmc import vmc_torque
from avmc.envs.observation import observe
from avmc.robot.scene import move_entering, native_step

__all__ = ["DISTANCE_SCALE_M", "FORCE_SCALE_N", "INVALID", "JUMPED", "LAW_FEATURES", "LAYOUT",
           "RAN", "SPEED_SCALE_M_S", "UNSTABLE", "bind", "feature_offsets", "finish_bound",
           "finish_step", "law_action", "play_bound", "run_law_steps", "step_bound",
           "write_extras"]

# A gain law's features, by code (their order here): what each reads of the observation.
LAW_FEATURES = ("distance", "speed", "time", "contact", "fragility")
DISTANCE_SCALE_M = 0.6  # |p_tar - p_E| / 0.6 m - 0.5
SPEED_SCALE_M_S = 1.0  # |pdot_E| / 1 m/s - 0.5
FORCE_SCALE_N = 40.0  # |F_hand| / 40 N - 0.5
# how run_law_steps stopped
RAN, UNSTABLE, JUMPED, INVALID = 0, 1, 2, 3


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
    1 to charge the total torque, 1 to weigh each obstacle's force by its cost, 2.0, and the
    physics step [s]). F^2 is pow(F, 2.0), as Python's ``F**2`` is (libm's pow, 1 ulp off
    F * F on ~0.1 % of values): the exponent is read at run time, so that LLVM does not fold
    it into a product."""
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
def _advance(box, vmc, delay_line, clock, motion, scene, step_s):  # pragma: no cover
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
def _one_step(box, vmc, delay_line, clock, motion, scene, sensor, extras, settings, trace
              ):  # pragma: no cover - numba
    """Step ``clock[0]`` with the gains in ``box``'s values, recorded at its index: RAN,
    UNSTABLE (made, not counted or recorded) or JUMPED (made and counted, its end left to
    :func:`finish_step` once the target has moved)."""
    t = clock[0]
    force, stable = _advance(box, vmc, delay_line, clock, motion, scene, settings[5])
    if not stable:
        return UNSTABLE
    clock[0] = t + 1
    trace[2][t] = force
    trace[5][t, :] = box[3]
    if clock[0] == clock[2]:
        return JUMPED
    finish_step(t, vmc, sensor, extras, settings, clock, trace)
    return RAN


@njit(cache=True)
def run_law_steps(law, box, vmc, delay_line, clock, motion, scene, sensor, extras, settings,
                  trace):  # pragma: no cover - numba
    """Physics steps from ``clock[0]`` (steps done) until ``clock[1]`` (``clock``: steps
    done, the last to make, the one after which the target jumps, the episode's, the delay
    line's head), the gains from the law, each recorded at its index in ``trace``
    (observations (T + 1, d), error, F_rep, reward, terms (T, 4), gains (T, n), torque
    (T, nv), |F_k| of the last step): RAN, or the UNSTABLE or JUMPED step it stopped at."""
    coefficients, codes, feature_at, action = law
    observations = trace[0]
    low, half_span, log_scale, values = box[:4]
    while clock[0] < clock[1]:
        law_action(coefficients, codes, feature_at, observations[clock[0]], action)
        map_from_unit_box(action, low, half_span, log_scale, values)
        status = _one_step(box, vmc, delay_line, clock, motion, scene, sensor, extras,
                           settings, trace)
        if status != RAN:
            return status
    return RAN


def feature_offsets(layout) -> np.ndarray:
    """Where law_action reads each feature of LAW_FEATURES in an observation of ``layout`` (an
    ObservationLayout; 0 for one it does not observe)."""
    ee = layout.end_effector
    return np.array([layout.error(ee).start, layout.velocity(ee).start, layout.time.start,
                     layout.contact.start, layout.obstacle_costs.start], dtype=np.int64)


# ---------------------------------------------------------------- an env's arrays, bound once
# A kernel called with the ~70 arrays of an env as arguments spends ~7 us unboxing them (numba
# reads each argument's type and layout, ~100 ns an array), as long as the physics step.
# :func:`bind` writes their addresses and shapes into two arrays instead, and the kernels
# view the same memory through them (``carray``): an env binds at each reset and wherever
# it replaces one of its arrays (ReachEnv._bind), and keeps the arrays alive while bound.
F1, F2, I1, B1, B2, WARNINGS, F32_2, ADDRESS = range(8)  # what each table entry views
_KIND_DTYPES = {F1: np.float64, F2: np.float64, I1: np.int64, B1: np.bool_, B2: np.bool_,
                WARNINGS: np.int32, F32_2: np.float32}
_KIND_NDIM = {F1: 1, F2: 2, I1: 1, B1: 1, B2: 2, WARNINGS: 1, F32_2: 2}
# the table's layout: one kind per entry, in the order _unpack reads them
BOX = (F1, F1, B1, F1, F1, F1, F1, F1)  # low, half_span, log_scale, values, Kp, Kd, alpha.., held
VMC = (F2, F2, F2, F2, F1, F1, F2, F1, F1, F1, F1)  # VirtualModelController.torque's arrays
DELAY = (F2,)
MOTION = (F2, F2, F1, F1, F2, F2, F2, I1)  # Scene.entry_arguments
SCENE = (ADDRESS, ADDRESS, F1, F1, F2, F2, I1, F1, F1, B2, F2, F1, F1, F1, F2, F2, F1, F2, F2,
         F1, F2, WARNINGS)  # Scene.native_arguments
SENSOR = (F2, I1, B2, F2, F2, F1, F1)  # site_xpos, site_ids, site_chain, xaxis, xanchor, qvel,
# the target
EXTRAS = (I1, F2, F1, F2, I1, F1, F2, F1)
SETTINGS = (F1,)
TRACE = (F32_2, F1, F1, F1, F2, F2, F2, F1)
LAYOUT = BOX + VMC + DELAY + MOTION + SCENE + SENSOR + EXTRAS + SETTINGS + TRACE


def bind(groups: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(addresses, shapes) of the arrays in ``groups`` (box, vmc, delay line, motion, scene,
    sensor, extras, settings, trace: the tuples of run_law_steps' arguments), in LAYOUT's
    order; ValueError for an array of another dtype or dimension, or not contiguous."""
    values = [v for group in groups for v in (group if isinstance(group, tuple) else (group,))]
    if len(values) != len(LAYOUT):
        raise ValueError(f"{len(values)} arrays to bind, the layout has {len(LAYOUT)}")
    table, shapes = np.zeros(len(values), np.uint64), np.zeros((len(values), 2), np.int64)
    for i, (value, kind) in enumerate(zip(values, LAYOUT, strict=True)):
        if kind == ADDRESS:
            table[i] = value
            continue
        if value.dtype != _KIND_DTYPES[kind] or value.ndim != _KIND_NDIM[kind] or not (
                kind == WARNINGS or value.flags.c_contiguous):
            raise ValueError(f"entry {i}: a {value.ndim}-D {value.dtype} array "
                             f"({'' if value.flags.c_contiguous else 'not '}contiguous) where "
                             f"a {_KIND_NDIM[kind]}-D {np.dtype(_KIND_DTYPES[kind])} one goes")
        if kind == WARNINGS and value.strides != (8,):  # every second int32 of mjData's structs
            raise ValueError(f"entry {i}: warning counts with strides {value.strides}")
        table[i] = value.ctypes.data
        shapes[i] = value.shape if value.ndim == 2 else (1, value.shape[0])
    return table, shapes


def _pointer(numba_type):
    @intrinsic
    def pointer(typingctx, address):  # pragma: no cover - compiled
        """An address (uint64) as a pointer to ``numba_type``."""
        pointer_type = types.CPointer(numba_type)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(pointer_type))
        return pointer_type(address), codegen
    return pointer


_f64, _i64, _bool, _i32, _f32 = (_pointer(t) for t in (types.float64, types.int64,
                                                        types.boolean, types.int32,
                                                        types.float32))


@njit(cache=True)
def _f1(table, shapes, i):  # pragma: no cover - numba
    return carray(_f64(table[i]), (shapes[i, 1],))


@njit(cache=True)
def _f2(table, shapes, i):  # pragma: no cover - numba
    return carray(_f64(table[i]), (shapes[i, 0], shapes[i, 1]))


@njit(cache=True)
def _i1(table, shapes, i):  # pragma: no cover - numba
    return carray(_i64(table[i]), (shapes[i, 1],))


@njit(cache=True)
def _b2(table, shapes, i):  # pragma: no cover - numba
    return carray(_bool(table[i]), (shapes[i, 0], shapes[i, 1]))


@njit(cache=True)
def _unpack(table, shapes):  # pragma: no cover - numba
    """The groups :func:`bind` bound, viewed in place (indices: LAYOUT)."""
    box = (_f1(table, shapes, 0), _f1(table, shapes, 1),
           carray(_bool(table[2]), (shapes[2, 1],)), _f1(table, shapes, 3),
           _f1(table, shapes, 4), _f1(table, shapes, 5), _f1(table, shapes, 6),
           _f1(table, shapes, 7))
    vmc = (_f2(table, shapes, 8), _f2(table, shapes, 9), _f2(table, shapes, 10),
           _f2(table, shapes, 11), _f1(table, shapes, 12), _f1(table, shapes, 13),
           _f2(table, shapes, 14), _f1(table, shapes, 15), _f1(table, shapes, 16),
           _f1(table, shapes, 17), _f1(table, shapes, 18))
    delay = _f2(table, shapes, 19)
    motion = (_f2(table, shapes, 20), _f2(table, shapes, 21), _f1(table, shapes, 22),
              _f1(table, shapes, 23), _f2(table, shapes, 24), _f2(table, shapes, 25),
              _f2(table, shapes, 26), _i1(table, shapes, 27))
    warnings = carray(_i32(table[49]), (2 * shapes[49, 1] - 1,))[::2]
    scene = (table[28], table[29], _f1(table, shapes, 30), _f1(table, shapes, 31),
             _f2(table, shapes, 32), _f2(table, shapes, 33), _i1(table, shapes, 34),
             _f1(table, shapes, 35), _f1(table, shapes, 36), _b2(table, shapes, 37),
             _f2(table, shapes, 38), _f1(table, shapes, 39), _f1(table, shapes, 40),
             _f1(table, shapes, 41), _f2(table, shapes, 42), _f2(table, shapes, 43),
             _f1(table, shapes, 44), _f2(table, shapes, 45), _f2(table, shapes, 46),
             _f1(table, shapes, 47), _f2(table, shapes, 48), warnings)
    sensor = (_f2(table, shapes, 50), _i1(table, shapes, 51), _b2(table, shapes, 52),
              _f2(table, shapes, 53), _f2(table, shapes, 54), _f1(table, shapes, 55),
              _f1(table, shapes, 56))
    extras = (_i1(table, shapes, 57), _f2(table, shapes, 58), _f1(table, shapes, 59),
              _f2(table, shapes, 60), _i1(table, shapes, 61), _f1(table, shapes, 62),
              _f2(table, shapes, 63), _f1(table, shapes, 64))
    settings = _f1(table, shapes, 65)
    trace = (carray(_f32(table[66]), (shapes[66, 0], shapes[66, 1])), _f1(table, shapes, 67),
             _f1(table, shapes, 68), _f1(table, shapes, 69), _f2(table, shapes, 70),
             _f2(table, shapes, 71), _f2(table, shapes, 72), _f1(table, shapes, 73))
    return box, vmc, delay, motion, scene, sensor, extras, settings, trace


@njit(cache=True)
def step_bound(table, shapes, clock, action, steps, jump_step, delay_head
               ):  # pragma: no cover - numba
    """One env step of a bound env with ``action`` (its gains through the box first), from
    ``steps`` done (``clock`` takes them, the jump's step and the delay line's head): RAN,
    INVALID (a non-finite action: nothing stepped), UNSTABLE or JUMPED (:func:`_one_step`);
    then the step's reward, error and F_rep (its trace row) and the delay line's head."""
    box, vmc, delay, motion, scene, sensor, extras, settings, trace = _unpack(table, shapes)
    clock[0], clock[1], clock[2], clock[4] = steps, steps + 1, jump_step, delay_head
    if not map_from_unit_box(action, box[0], box[1], box[2], box[3]):
        return INVALID, 0.0, 0.0, 0.0, delay_head
    status = _one_step(box, vmc, delay, clock, motion, scene, sensor, extras, settings, trace)
    return status, trace[3][steps], trace[1][steps], trace[2][steps], clock[4]


@njit(cache=True)
def finish_bound(table, shapes, clock):  # pragma: no cover - numba
    """:func:`finish_step` of the step just made (a jump's, once the target has moved);
    returns its reward and error."""
    box, vmc, delay, motion, scene, sensor, extras, settings, trace = _unpack(table, shapes)
    t = clock[0] - 1
    finish_step(t, vmc, sensor, extras, settings, clock, trace)
    return trace[3][t], trace[1][t]


@njit(cache=True)
def play_bound(table, shapes, law, clock):  # pragma: no cover - numba
    """:func:`run_law_steps` on a bound env."""
    box, vmc, delay, motion, scene, sensor, extras, settings, trace = _unpack(table, shapes)
    return run_law_steps(law, box, vmc, delay, clock, motion, scene, sensor, extras, settings,
                         trace)
