"""Compliant obstacle contact: an explicit N/m penalty spring between arm capsules and spheres.

MuJoCo's soft contacts are acceleration-level (their "stiffness" is not N/m), so the obstacles are
visual-only geoms and their reaction is computed here. For every arm capsule (or sphere) whose
axis comes within r_arm + r_obstacle of an obstacle centre, the penetration depth delta [m] and
the unit normal n (from the sphere centre toward the closest point of the capsule axis) give

    f = max(0, k delta - b v_n),   F = f n,

with v_n the normal velocity of the arm's contact point (positive = separating), applied to the arm
body at the middle of the overlap as the generalised force J^T F. F_rep is the sum of |F| over
all contacts [N]. The distance agrees with MuJoCo's ``mj_geomDistance`` (tests/test_contact.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit

from avmc.robot.kinematics import DataViews, chain_mask, point_jacobian

__all__ = ["apply_obstacle_forces", "capsule_sphere_penetration", "ContactGeoms",
           "obstacle_reaction", "ObstacleSet"]


@dataclass(frozen=True)
class ContactGeoms:
    """Geoms that can touch obstacles: capsules, or spheres (half-length 0), of one model."""

    geom_ids: np.ndarray  # (G,)
    radius_m: np.ndarray  # (G,)
    half_length_m: np.ndarray  # (G,)
    chain: np.ndarray  # (G, nv) joints that move each geom's body

    @classmethod
    def from_model(cls, model: mujoco.MjModel, geom_ids: list[int]) -> ContactGeoms:
        ids = np.asarray(geom_ids, dtype=np.int64)
        types = model.geom_type[ids]
        capsule = types == mujoco.mjtGeom.mjGEOM_CAPSULE
        if not np.all(capsule | (types == mujoco.mjtGeom.mjGEOM_SPHERE)):
            raise ValueError("contact geoms must be capsules or spheres")
        half = np.where(capsule, model.geom_size[ids, 1], 0.0)
        chain = chain_mask(model, model.geom_bodyid[ids])
        return cls(ids, model.geom_size[ids, 0].copy(), half, chain)


@dataclass(frozen=True)
class ObstacleSet:
    """The active obstacles of an episode: spheres with linear spring-dampers (K of them)."""

    center_m: np.ndarray  # (K, 3)
    radius_m: np.ndarray  # (K,)
    stiffness_n_per_m: np.ndarray  # (K,)
    damping_n_s_per_m: np.ndarray  # (K,)

    @classmethod
    def from_spheres(cls, spheres) -> ObstacleSet:
        return cls(
            np.array([s.center_m for s in spheres], dtype=float).reshape(-1, 3),
            np.array([s.radius_m for s in spheres], dtype=float),
            np.array([s.stiffness_n_per_m for s in spheres], dtype=float),
            np.array([s.damping_n_s_per_m for s in spheres], dtype=float),
        )


@njit(cache=True)
def capsule_sphere_penetration(
    capsule_center, capsule_axis, half_length, capsule_radius, sphere_center, sphere_radius,
    normal_out,
):  # pragma: no cover - numba
    """Penetration depth [m] (negative when apart) and the unit normal sphere -> capsule."""
    t = 0.0
    for c in range(3):
        t += (sphere_center[c] - capsule_center[c]) * capsule_axis[c]
    t = min(max(t, -half_length), half_length)
    dist2 = 0.0
    for c in range(3):
        normal_out[c] = capsule_center[c] + t * capsule_axis[c] - sphere_center[c]
        dist2 += normal_out[c] * normal_out[c]
    dist = np.sqrt(dist2)
    for c in range(3):
        normal_out[c] = normal_out[c] / dist if dist > 1e-12 else (1.0 if c == 2 else 0.0)
    return capsule_radius + sphere_radius - dist


@njit(cache=True)
def obstacle_reaction(
    geom_xpos, geom_xmat, geom_ids, radius, half_length, chain,
    center, obstacle_radius, stiffness, damping, xaxis, xanchor, qvel, qfrc_out,
):  # pragma: no cover - numba
    """Add every contact's J^T F to qfrc_out and return F_rep = sum |F| [N]."""
    nv = qvel.shape[0]
    jac = np.empty((3, nv))
    normal = np.empty(3)
    axis = np.empty(3)
    point = np.empty(3)
    total = 0.0
    for g in range(geom_ids.shape[0]):
        gid = geom_ids[g]
        for c in range(3):
            axis[c] = geom_xmat[gid, 3 * c + 2]  # the geom's z axis (third column)
        for k in range(center.shape[0]):
            depth = capsule_sphere_penetration(geom_xpos[gid], axis, half_length[g], radius[g],
                                               center[k], obstacle_radius[k], normal)
            if depth <= 0.0:
                continue
            for c in range(3):
                point[c] = center[k, c] + (obstacle_radius[k] - 0.5 * depth) * normal[c]
            point_jacobian(point, chain[g], xaxis, xanchor, jac)
            normal_speed = 0.0
            for c in range(3):
                for j in range(nv):
                    normal_speed += normal[c] * jac[c, j] * qvel[j]
            f = stiffness[k] * depth - damping[k] * normal_speed
            if f <= 0.0:
                continue
            for j in range(nv):
                qfrc_out[j] += f * (normal[0] * jac[0, j] + normal[1] * jac[1, j]
                                    + normal[2] * jac[2, j])
            total += f
    return total


def apply_obstacle_forces(
    views: DataViews, geoms: ContactGeoms, obstacles: ObstacleSet, qfrc_out: np.ndarray
) -> float:
    """Add the obstacles' reaction to ``qfrc_out`` (nv,) and return F_rep = sum |F| [N]."""
    return obstacle_reaction(
        views.geom_xpos, views.geom_xmat, geoms.geom_ids, geoms.radius_m, geoms.half_length_m,
        geoms.chain, obstacles.center_m, obstacles.radius_m, obstacles.stiffness_n_per_m,
        obstacles.damping_n_s_per_m, views.xaxis, views.xanchor, views.qvel, qfrc_out,
    )
