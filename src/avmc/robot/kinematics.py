"""Translational Jacobians of points on a serial chain of hinges, compiled with numba.

For a point p on body b and hinge j (world axis a_j through anchor r_j) that moves b,
column j of the 3 x nv Jacobian is a_j x (p - r_j); joints that do not move b give zero columns.
The Panda is such a chain; ``chain_mask`` says which joints move which body. The result equals
MuJoCo's ``mj_jacSite`` / ``mj_jac`` (tests/test_controller.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit

__all__ = ["chain_mask", "DataViews", "node_kinematics", "point_jacobian", "reach_configuration"]


@dataclass(frozen=True)
class DataViews:
    """The mjData arrays that avmc's kernels read. The views stay valid for the data's lifetime,
    while fetching them through ``data.*`` builds a new wrapper object on every access."""

    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    site_xpos: np.ndarray
    xaxis: np.ndarray
    xanchor: np.ndarray
    qvel: np.ndarray
    qfrc_gravcomp: np.ndarray

    @classmethod
    def of(cls, data: mujoco.MjData) -> DataViews:
        return cls(data.geom_xpos, data.geom_xmat, data.site_xpos, data.xaxis, data.xanchor,
                   data.qvel, data.qfrc_gravcomp)


def chain_mask(model: mujoco.MjModel, body_ids: np.ndarray) -> np.ndarray:
    """(len(body_ids), nv) bool: True where joint j moves body b (hinge-only models)."""
    hinge = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    if not hinge.all() or model.nv != model.njnt or np.any(model.jnt_dofadr != np.arange(model.nv)):
        raise ValueError("avmc kinematics needs a model whose degrees of freedom are all hinges")
    mask = np.zeros((len(body_ids), model.nv), dtype=np.bool_)
    for row, body in enumerate(body_ids):
        b = int(body)
        while b > 0:
            joints = np.nonzero(model.jnt_bodyid == b)[0]
            mask[row, joints] = True
            b = int(model.body_parentid[b])
    return mask


@njit(cache=True)
def point_jacobian(point, chain_row, xaxis, xanchor, out):  # pragma: no cover - numba
    """Write the 3 x nv translational Jacobian of a world point on a chain into ``out``."""
    for j in range(out.shape[1]):
        if chain_row[j]:
            ax, ay, az = xaxis[j, 0], xaxis[j, 1], xaxis[j, 2]
            rx = point[0] - xanchor[j, 0]
            ry = point[1] - xanchor[j, 1]
            rz = point[2] - xanchor[j, 2]
            out[0, j] = ay * rz - az * ry
            out[1, j] = az * rx - ax * rz
            out[2, j] = ax * ry - ay * rx
        else:
            out[0, j] = 0.0
            out[1, j] = 0.0
            out[2, j] = 0.0


@njit(cache=True)
def node_kinematics(
    site_xpos, site_ids, site_chain, xaxis, xanchor, qvel, position_out, velocity_out, jacobian_out
):  # pragma: no cover - numba
    """Positions p_i, velocities pdot_i = J_i qdot and Jacobians J_i (stacked) of k sites."""
    nv = qvel.shape[0]
    for i in range(site_ids.shape[0]):
        for c in range(3):
            position_out[i, c] = site_xpos[site_ids[i], c]
        jac = jacobian_out[3 * i : 3 * i + 3]
        point_jacobian(position_out[i], site_chain[i], xaxis, xanchor, jac)
        for c in range(3):
            v = 0.0
            for j in range(nv):
                v += jac[c, j] * qvel[j]
            velocity_out[i, c] = v


def reach_configuration(
    model: mujoco.MjModel,
    scratch: mujoco.MjData,
    site_id: int,
    target_m: np.ndarray,
    start_q_rad: np.ndarray,
    iterations: int = 200,
    tolerance_m: float = 1e-4,
    damping: float = 1e-2,
    posture_gain: float = 0.1,
) -> np.ndarray:
    """Joint angles that put ``site_id`` at ``target_m``, from ``start_q_rad``.

    Damped least squares on the site position, q <- q + J^T (J J^T + d^2 I)^-1 e, with a small
    null-space pull back toward the start pose and the joint limits enforced; ``scratch`` is an
    MjData of ``model`` whose state is overwritten. Returns the best configuration found.
    """
    q = np.array(start_q_rad, dtype=float)
    low, high = model.jnt_range[:, 0], model.jnt_range[:, 1]
    jac = np.empty((3, model.nv))
    best_q, best_error = q.copy(), np.inf
    eye = np.eye(model.nv)
    for _ in range(iterations):
        scratch.qpos[:] = q
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        error = np.asarray(target_m) - scratch.site_xpos[site_id]
        norm = float(np.linalg.norm(error))
        if norm < best_error:
            best_q, best_error = q.copy(), norm
        if norm < tolerance_m:
            break
        mujoco.mj_jacSite(model, scratch, jac, None, site_id)
        pinv = jac.T @ np.linalg.inv(jac @ jac.T + damping**2 * np.eye(3))
        step = pinv @ error + posture_gain * (eye - pinv @ jac) @ (start_q_rad - q)
        q = np.clip(q + step, low, high)
    return best_q
