"""The closed loop compiled: ReachEnv's step in one numba call, and a gain law's episode in one.

Each step is the operations of ``ReachEnv._physics_step`` in the same order: the gains through
the action box, eqs. 2-4, the actuation delay, the entering obstacles, the obstacles' reaction
and MuJoCo's step (``Scene.step``'s native kernel), eq. 5 with its extras, eq. 9. The env binds
its arrays once (:func:`bind`: their addresses in a table, which the kernels view in place)
and calls :func:`step_bound` for an env step. A gain law maps the observation to an action,
each component

    a_k = clip(c_k0 + sum_j c_kj s_j, -1, 1)

with the features s_j of ``LAW_FEATURES`` (scaled to about [-0.5, 0.5]); constant gains are the
law with no features. :func:`run_law_steps` plays one for a run of steps, recording what an
episode trace records, and stops at an unstable step or where the target jumps (the env moves
it in Python, then :func:`finish_step` ends that step). Both are bit for bit the env's Python
composition of the same step (``scene.native = False``; tests/test_loop.py).
"""

from __future__ import annotations

import numpy as np
from numba import carray, njit, types
from numba.extending import intrinsic

from avmc.control.gains import map_from_unit_box
from avmc.control.vmc import vmc_torque
from avmc.envs.observation import observe
from avmc.envs.reward import step_reward
from avmc.robot.scene import move_entering, native_step

__all__ = ["DISTANCE_SCALE_M", "FORCE_SCALE_N", "INVALID", "JUMPED", "LAW_FEATURES", "LAYOUT",
           "RAN", "SPEED_SCALE_M_S", "UNSTABLE", "bind", "feature_offsets",
           "finish_step", "law_action", "run_law_steps", "step_bound",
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
# the table's layout: one kind per entry, in the order of the indices below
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
    sensor, extras, settings, trace: ReachEnv._loop_groups), in LAYOUT's order; ValueError for
    an array of another dtype or dimension, or not contiguous."""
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


@njit(cache=True, inline='always')
def _f1(table, shapes, i):  # pragma: no cover - numba
    return carray(_f64(table[i]), (shapes[i, 1],))


@njit(cache=True, inline='always')
def _f2(table, shapes, i):  # pragma: no cover - numba
    return carray(_f64(table[i]), (shapes[i, 0], shapes[i, 1]))


@njit(cache=True, inline='always')
def _i1(table, shapes, i):  # pragma: no cover - numba
    return carray(_i64(table[i]), (shapes[i, 1],))


@njit(cache=True, inline='always')
def _b2(table, shapes, i):  # pragma: no cover - numba
    return carray(_bool(table[i]), (shapes[i, 0], shapes[i, 1]))


# Indices of the bound table (LAYOUT's order), by what the entry holds.
LOW, HALF_SPAN, LOG_SCALE, VALUES, KP, KD, COORDINATION, HELD = range(8)
POSITIONS, VELOCITIES, JACOBIAN, REFERENCES, GRAVITY, LIMIT, NODE_FORCE, WEIGHTS, TASK, TORQUE, \
    NORMS = range(8, 19)
DELAY_LINE = 19
ENTRIES = 20  # Scene.entry_arguments, 8 entries
NATIVE = 28  # Scene.native_arguments, 22 entries
SITE_XPOS, SITE_IDS, SITE_CHAIN, XAXIS, XANCHOR, QVEL, TARGET = range(50, 57)
EXTRAS_AT, CENTER, RADIUS, GEOM_FORCE, HAND_ROWS, COSTS, OBSTACLE_FORCE, SQRT_COST = \
    range(57, 65)
SETTINGS_AT = 65
OBSERVATIONS, ERRORS, FORCES, REWARDS, TERMS, GAINS, TORQUES, PER_OBSTACLE = range(66, 74)


@njit(cache=True, inline='always')
def _copy(source, out):  # pragma: no cover - numba
    """out[:] = source, without the shape check's error message (which compiles numba's
    string formatting: seconds of a cold start)."""
    for i in range(out.shape[0]):
        out[i] = source[i]


@njit(cache=True, inline='always')
def _advance(table, shapes, clock, settings):  # pragma: no cover - numba
    """Eqs. 2-4 from the gains in the values entry, the delay line, the entering obstacles and
    one physics step (Scene.step); returns (F_rep, stable)."""
    coordination, held = _f1(table, shapes, COORDINATION), _f1(table, shapes, HELD)
    for i in range(held.shape[0]):
        coordination[i] = held[i]
    task = _f1(table, shapes, TASK)
    vmc_torque(_f2(table, shapes, POSITIONS), _f2(table, shapes, VELOCITIES),
               _f2(table, shapes, JACOBIAN), _f1(table, shapes, KP), _f1(table, shapes, KD),
               coordination, _f2(table, shapes, REFERENCES), _f1(table, shapes, GRAVITY),
               _f1(table, shapes, LIMIT), _f2(table, shapes, NODE_FORCE),
               _f1(table, shapes, WEIGHTS), task, _f1(table, shapes, TORQUE),
               _f1(table, shapes, NORMS))
    starts = _f2(table, shapes, ENTRIES)
    if starts.shape[0] > 0:
        move_entering(clock[0] * settings[5], starts, _f2(table, shapes, ENTRIES + 1),
                      _f1(table, shapes, ENTRIES + 2), _f1(table, shapes, ENTRIES + 3),
                      _f2(table, shapes, ENTRIES + 4), _f2(table, shapes, ENTRIES + 5),
                      _f2(table, shapes, ENTRIES + 6), _i1(table, shapes, ENTRIES + 7))
    delay_line, motor = _f2(table, shapes, DELAY_LINE), task
    if delay_line.shape[0] > 0:  # the torque of delay steps ago goes out, this one joins
        head = clock[4]
        motor = delay_line[head].copy()
        _copy(task, delay_line[head])
        clock[4] = (head + 1) % delay_line.shape[0]
    n = NATIVE
    warnings = carray(_i32(table[n + 21]), (2 * shapes[n + 21, 1] - 1,))[::2]
    return native_step(
        motor, table[n], table[n + 1], _f1(table, shapes, n + 2), _f1(table, shapes, n + 3),
        _f2(table, shapes, n + 4), _f2(table, shapes, n + 5), _i1(table, shapes, n + 6),
        _f1(table, shapes, n + 7), _f1(table, shapes, n + 8), _b2(table, shapes, n + 9),
        _f2(table, shapes, n + 10), _f1(table, shapes, n + 11), _f1(table, shapes, n + 12),
        _f1(table, shapes, n + 13), _f2(table, shapes, n + 14), _f2(table, shapes, n + 15),
        _f1(table, shapes, n + 16), _f2(table, shapes, n + 17), _f2(table, shapes, n + 18),
        _f1(table, shapes, n + 19), _f2(table, shapes, n + 20), warnings)


@njit(cache=True)
def finish_step(table, shapes, clock):  # pragma: no cover - numba
    """The end of the step just made (its F_rep in the trace): the nodes' kinematics, eq. 5
    and its extras, |F_k| per obstacle and eq. 9, recorded at its index; returns (reward,
    error)."""
    t, settings = clock[0] - 1, _f1(table, shapes, SETTINGS_AT)
    obs = carray(_f32(table[OBSERVATIONS]), (shapes[OBSERVATIONS, 0],
                                              shapes[OBSERVATIONS, 1]))[t + 1]
    error = observe(_f2(table, shapes, SITE_XPOS), _i1(table, shapes, SITE_IDS),
                    _b2(table, shapes, SITE_CHAIN), _f2(table, shapes, XAXIS),
                    _f2(table, shapes, XANCHOR), _f1(table, shapes, QVEL),
                    _f2(table, shapes, REFERENCES), _f1(table, shapes, TARGET),
                    _f2(table, shapes, POSITIONS), _f2(table, shapes, VELOCITIES),
                    _f2(table, shapes, JACOBIAN), obs)
    torque = _f1(table, shapes, TORQUE)
    write_extras(obs, _i1(table, shapes, EXTRAS_AT), _f2(table, shapes, CENTER),
                 _f1(table, shapes, RADIUS), _f2(table, shapes, GEOM_FORCE),
                 _i1(table, shapes, HAND_ROWS), torque, clock[0] / clock[3],
                 _f1(table, shapes, COSTS))
    force = _f1(table, shapes, FORCES)[t]
    obstacle_force, per_obstacle = _f2(table, shapes, OBSTACLE_FORCE), \
        _f1(table, shapes, PER_OBSTACLE)
    for k in range(obstacle_force.shape[0]):
        f = obstacle_force[k]
        per_obstacle[k] = (np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) if force
                           else 0.0)
    reward = step_reward(error, _f1(table, shapes, NORMS), force, per_obstacle,
                     _f1(table, shapes, SQRT_COST), settings, _f2(table, shapes, TERMS)[t])
    _f1(table, shapes, REWARDS)[t] = reward
    _f1(table, shapes, ERRORS)[t] = error
    _copy(torque, _f2(table, shapes, TORQUES)[t])
    return reward, error


@njit(cache=True, inline='always')
def _one_step(table, shapes, clock):  # pragma: no cover - numba
    """Step ``clock[0]`` with the gains in the values entry, recorded at its index: RAN,
    UNSTABLE (made, not counted or recorded) or JUMPED (made and counted, its end left to
    :func:`finish_step` once the target has moved)."""
    t, settings = clock[0], _f1(table, shapes, SETTINGS_AT)
    force, stable = _advance(table, shapes, clock, settings)
    if not stable:
        return UNSTABLE
    clock[0] = t + 1
    _f1(table, shapes, FORCES)[t] = force
    _copy(_f1(table, shapes, VALUES), _f2(table, shapes, GAINS)[t])
    if clock[0] == clock[2]:
        return JUMPED
    finish_step(table, shapes, clock)
    return RAN


@njit(cache=True)
def run_law_steps(table, shapes, coefficients, codes, feature_at, clock
                  ):  # pragma: no cover - numba
    """Physics steps of a bound env from ``clock[0]`` (steps done) until ``clock[1]``
    (``clock``: steps done, the last to make, the one after which the target jumps, the
    episode's, the delay line's head), the gains from the law of ``coefficients`` and
    ``codes`` (:func:`law_action`), each recorded at its index in the trace (observations
    (T + 1, d), error, F_rep, reward, eq. 9's terms (T, 4), gains (T, n), torque (T, nv), |F_k|
    of the last step): RAN, or the UNSTABLE or JUMPED step it stopped at."""
    observations = carray(_f32(table[OBSERVATIONS]), (shapes[OBSERVATIONS, 0],
                                                       shapes[OBSERVATIONS, 1]))
    low, half_span, values = _f1(table, shapes, LOW), _f1(table, shapes, HALF_SPAN), \
        _f1(table, shapes, VALUES)
    log_scale = carray(_bool(table[LOG_SCALE]), (shapes[LOG_SCALE, 1],))
    action = np.empty(coefficients.shape[0], dtype=np.float32)
    while clock[0] < clock[1]:
        law_action(coefficients, codes, feature_at, observations[clock[0]], action)
        map_from_unit_box(action, low, half_span, log_scale, values)
        status = _one_step(table, shapes, clock)
        if status != RAN:
            return status
    return RAN


@njit(cache=True)
def step_bound(table, shapes, clock, action, steps, jump_step, delay_head
               ):  # pragma: no cover - numba
    """One env step of a bound env with ``action`` (float64; its gains through the box
    first), from ``steps`` done (``clock`` takes them, the jump's step and the delay line's
    head): RAN, INVALID (a non-finite action: nothing stepped), UNSTABLE or JUMPED
    (:func:`_one_step`); then the step's reward, error and F_rep (its trace row) and the delay
    line's head."""
    clock[0], clock[1], clock[2], clock[4] = steps, steps + 1, jump_step, delay_head
    log_scale = carray(_bool(table[LOG_SCALE]), (shapes[LOG_SCALE, 1],))
    if not map_from_unit_box(action, _f1(table, shapes, LOW), _f1(table, shapes, HALF_SPAN),
                             log_scale, _f1(table, shapes, VALUES)):
        return INVALID, 0.0, 0.0, 0.0, delay_head
    status = _one_step(table, shapes, clock)
    return (status, _f1(table, shapes, REWARDS)[steps], _f1(table, shapes, ERRORS)[steps],
            _f1(table, shapes, FORCES)[steps], clock[4])
