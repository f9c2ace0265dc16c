"""Published facts about the Franka Emika Panda used by avmc: DH table, limits, poses.

Sources are cited in ``assets/panda.xml``; this module keeps the same numbers in Python so that
tests can compare the MJCF against the DH product and so that nothing repeats them elsewhere.
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from avmc.errors import InputError

__all__ = ["dh_frames", "DH_TABLE", "FLANGE_OFFSET_M", "HAND_YAW_RAD", "JOINT_LOWER_RAD",
           "JOINT_NAMES", "JOINT_UPPER_RAD", "JOINT_VELOCITY_LIMIT_RAD_S", "N_JOINTS", "panda_xml",
           "READY_POSE_RAD", "TCP_OFFSET_M", "torque_limits_nm", "TORQUE_LIMITS_NM"]

N_JOINTS = 7

# Franka's modified (Craig) DH table: rows (a_m, d_m, alpha_rad); joint angle adds to theta.
DH_TABLE: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
FLANGE_OFFSET_M = 0.107
HAND_YAW_RAD = -np.pi / 4
TCP_OFFSET_M = 0.1034  # Franka Hand tool centre point beyond the flange, along the flange z axis

JOINT_LOWER_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
JOINT_VELOCITY_LIMIT_RAD_S = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])

READY_POSE_RAD = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

TORQUE_LIMITS_NM: dict[str, np.ndarray] = {
    "paper": np.full(N_JOINTS, 120.0),  # the paper's Table 1
    "franka": np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),  # Franka datasheet
}

JOINT_NAMES = tuple(f"joint{i}" for i in range(1, N_JOINTS + 1))


def panda_xml() -> str:
    """The MJCF text of the arm shipped in the package."""
    return resources.files("avmc.assets").joinpath("panda.xml").read_text()


def torque_limits_nm(preset: str) -> np.ndarray:
    """Per-joint torque limit [N m] of a preset ("paper" or "franka")."""
    try:
        return TORQUE_LIMITS_NM[preset].copy()
    except KeyError:
        raise InputError(
            f"unknown torque-limit preset {preset!r}; allowed: {', '.join(TORQUE_LIMITS_NM)}"
        ) from None


def _dh_transform(a_m: float, d_m: float, alpha_rad: float, theta_rad: float) -> np.ndarray:
    """Modified DH: Rot_x(alpha) Trans_x(a) Rot_z(theta) Trans_z(d)."""
    ca, sa = np.cos(alpha_rad), np.sin(alpha_rad)
    ct, st = np.cos(theta_rad), np.sin(theta_rad)
    return np.array(
        [
            [ct, -st, 0.0, a_m],
            [st * ca, ct * ca, -sa, -d_m * sa],
            [st * sa, ct * sa, ca, d_m * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_frames(q_rad: np.ndarray) -> list[np.ndarray]:
    """World transforms of DH frames 1..7, the flange and the tool centre point (9 matrices)."""
    frames = []
    transform = np.eye(4)
    for (a_m, d_m, alpha_rad), theta in zip(DH_TABLE, q_rad, strict=True):
        transform = transform @ _dh_transform(a_m, d_m, alpha_rad, theta)
        frames.append(transform)
    flange = transform @ _dh_transform(0.0, FLANGE_OFFSET_M, 0.0, 0.0)
    tcp = flange @ _dh_transform(0.0, TCP_OFFSET_M, 0.0, HAND_YAW_RAD)
    return [*frames, flange, tcp]
