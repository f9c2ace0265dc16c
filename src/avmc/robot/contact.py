"""Compliant obstacle contact: an explicit N/m penalty spring between arm capsules and spheres.

MuJoCo's soft contacts are acceleration-level (their "stiffness" is not N/m), so the obstacles are
visual-only geoms and their reaction is computed here. For every arm capsule (or sphere) whose
axis comes within r_arm + r_obstacle of an obstacle centre, the penetration depth delta [m] and
the unit normal n (from the sphere centre toward the closest point of the capsule axis) give

    f = max(0, k delta - b v_n),   F = f n,

with v_n the normal velocity of the arm's contact point relative to the obstacle's (positive =
separating; an obstacle moves where the dynamic family lets one enter), applied to the arm
body at the middle of the overlap as the generalised force J^T F. The distance agrees with
MuJoCo's ``mj_geomDistance`` (tests/test_contact.py).

The arm's capsules overlap at its joints (link 5 and link 6, the wrist and the hand, ...). A
sphere pressed where two capsules overlap meets one surface, not two: a contact whose deepest
point lies inside another capsule that penetrates at least as deep is part of that capsule's
contact and is not counted again, neither in the physics nor in F_rep. What is counted:

* ``F_k`` = the net force obstacle k exerts on the arm, the vector sum of its counted contacts;
* ``F_rep`` = sum_k |F_k| [N], the paper's repulsive force at this step (one obstacle by
  default: the magnitude of its force). A sphere pinched from opposite sides would show a small
  net force; with obstacles a few centimetres wide beside the target we have not seen it.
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
    cost_scale: np.ndarray  # (K,) what pressing on each costs, relative to lambda_F
    velocity_m_s: np.ndarray  # (K, 3) each centre's velocity (0 unless it moves)

    @classmethod
    def from_spheres(cls, spheres) -> ObstacleSet:
        centers = np.array([s.center_m for s in spheres], dtype=float).reshape(-1, 3)
        return cls(
            centers,
            np.array([s.radius_m for s in spheres], dtype=float),
            np.array([s.stiffness_n_per_m for s in spheres], dtype=float),
            np.array([s.damping_n_s_per_m for s in spheres], dtype=float),
            np.array([s.cost_scale for s in spheres], dtype=float),
            np.zeros_like(centers),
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
def _inside_capsule(point, capsule_center, capsule_axis, half_length, radius):
    """Whether ``point`` lies inside (or on) a capsule (1 um tolerance)."""  # pragma: no cover
    t = 0.0
    for c in range(3):
        t += (point[c] - capsule_center[c]) * capsule_axis[c]
    t = min(max(t, -half_length), half_length)
    dist2 = 0.0
    for c in range(3):
        d = capsule_center[c] + t * capsule_axis[c] - point[c]
        dist2 += d * d
    return dist2 <= (radius + 1e-6) ** 2


@njit(cache=True)
def obstacle_reaction(
    geom_xpos, geom_xmat, geom_ids, radius, half_length, chain,
    center, obstacle_radius, stiffness, damping, xaxis, xanchor, qvel, qfrc_out,
    obstacle_force_out, geom_force_out, energy_out, obstacle_velocity,
):  # pragma: no cover - numba
    """Add every counted contact's J^T F to qfrc_out, write each obstacle's net force on the arm
    into obstacle_force_out (K, 3), the force on each arm geom into geom_force_out (G, 3) and
    each obstacle's stored spring energy sum 1/2 k delta^2 into energy_out (K,) [J], and return
    F_rep = sum_k |F_k| [N] (module docstring)."""
    nv = qvel.shape[0]
    n_geoms = geom_ids.shape[0]
    jac = np.empty((3, nv))
    axes = np.empty((n_geoms, 3))
    normals = np.empty((n_geoms, 3))
    deepest = np.empty((n_geoms, 3))
    depth = np.empty(n_geoms)
    point = np.empty(3)
    for g in range(n_geoms):
        for c in range(3):
            axes[g, c] = geom_xmat[geom_ids[g], 3 * c + 2]  # the geom's z axis (third column)
    total = 0.0
    for g in range(n_geoms):
        for c in range(3):
            geom_force_out[g, c] = 0.0
    for k in range(center.shape[0]):
        energy_out[k] = 0.0
        for c in range(3):
            obstacle_force_out[k, c] = 0.0
        for g in range(n_geoms):
            depth[g] = capsule_sphere_penetration(geom_xpos[geom_ids[g]], axes[g],
                                                  half_length[g], radius[g], center[k],
                                                  obstacle_radius[k], normals[g])
            for c in range(3):  # the point of the geom's surface deepest inside the sphere
                deepest[g, c] = center[k, c] + (obstacle_radius[k] - depth[g]) * normals[g, c]
        for g in range(n_geoms):
            if depth[g] <= 0.0:
                continue
            shadowed = False
            for h in range(n_geoms):
                if h == g or depth[h] <= 0.0 or depth[h] < depth[g] or (
                        depth[h] == depth[g] and h > g):
                    continue
                if _inside_capsule(deepest[g], geom_xpos[geom_ids[h]], axes[h], half_length[h],
                                   radius[h]):
                    shadowed = True  # the same contact as h's, counted once (with h)
                    break
            if shadowed:
                continue
            energy_out[k] += 0.5 * stiffness[k] * depth[g] * depth[g]  # the spring's energy
            for c in range(3):
                point[c] = center[k, c] + (obstacle_radius[k] - 0.5 * depth[g]) * normals[g, c]
            point_jacobian(point, chain[g], xaxis, xanchor, jac)
            normal_speed = 0.0
            for c in range(3):
                for j in range(nv):
                    normal_speed += normals[g, c] * jac[c, j] * qvel[j]
            normal_speed -= (normals[g, 0] * obstacle_velocity[k, 0]
                             + normals[g, 1] * obstacle_velocity[k, 1]
                             + normals[g, 2] * obstacle_velocity[k, 2])
            f = stiffness[k] * depth[g] - damping[k] * normal_speed
            if f <= 0.0:
                continue
            for j in range(nv):
                qfrc_out[j] += f * (normals[g, 0] * jac[0, j] + normals[g, 1] * jac[1, j]
                                    + normals[g, 2] * jac[2, j])
            for c in range(3):
                obstacle_force_out[k, c] += f * normals[g, c]
                geom_force_out[g, c] += f * normals[g, c]
        total += np.sqrt(obstacle_force_out[k, 0] ** 2 + obstacle_force_out[k, 1] ** 2
                         + obstacle_force_out[k, 2] ** 2)
    return total


def apply_obstacle_forces(
    views: DataViews, geoms: ContactGeoms, obstacles: ObstacleSet, qfrc_out: np.ndarray,
    obstacle_force_out: np.ndarray | None = None, geom_force_out: np.ndarray | None = None,
    energy_out: np.ndarray | None = None,
) -> float:
    """Add the obstacles' reaction to ``qfrc_out`` (nv,) and return F_rep [N]; each obstacle's
    net force on the arm goes into ``obstacle_force_out`` (K, 3) and the force on each geom into
    ``geom_force_out`` (G, 3) when given."""
    if obstacle_force_out is None:
        obstacle_force_out = np.empty((obstacles.radius_m.size, 3))
    if geom_force_out is None:
        geom_force_out = np.empty((geoms.geom_ids.size, 3))
    if energy_out is None:
        energy_out = np.empty(obstacles.radius_m.size)
    return obstacle_reaction(
        views.geom_xpos, views.geom_xmat, geoms.geom_ids, geoms.radius_m, geoms.half_length_m,
        geoms.chain, obstacles.center_m, obstacles.radius_m, obstacles.stiffness_n_per_m,
        obstacles.damping_n_s_per_m, views.xaxis, views.xanchor, views.qvel, qfrc_out,
        obstacle_force_out, geom_force_out, energy_out, obstacles.velocity_m_s,
    )
