"""The observation of eq. 5, named once: where each quantity sits in the vector.

    o_t = [p_i, pdot_i, r_i - p_i]_{i in V}  (+)  p_tar   (+ optional extras)

for the nodes i of the configuration, proximal first and the end-effector E last. ``r_i`` is
node i's reference point under the environment's reading of eq. 1 (``control/references.py``):
the target p_tar for every node in the literal reading, for E in every reading.

==========  =====================  =========  ===================================
index       quantity               unit       note
==========  =====================  =========  ===================================
9i + 0..2   p_i                    m          world frame, base at the origin
9i + 3..5   pdot_i = J_i qdot      m/s
9i + 6..8   r_i - p_i              m          for E: p_tar - p_E, the task error
9k + 0..2   p_tar                  m
9k + 3 ..   extras (off by default) see :class:`ObservationLayout`
==========  =====================  =========  ===================================

4-6-E: k = 3, 30 numbers; 6-E: 21; E: 12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from avmc.robot.kinematics import node_kinematics
from avmc.robot.scene import UNSTABLE_SPEED_RAD_S

__all__ = ["NODE_BLOCK", "ERROR", "POSITION", "VELOCITY", "ObservationLayout", "observe",
           "write_observation"]

# Bounds of the observation space (ObservationLayout.bounds), per coordinate:
WORKSPACE_M = 2.0  # positions: the Panda reaches 0.855 m from its shoulder at 0.333 m
# node speeds: 7 joints at the speed an episode is ended at, each on a lever of at most 1.2 m
NODE_SPEED_M_S = 7 * UNSTABLE_SPEED_RAD_S * 1.2
CONTACT_FORCE_N = 1e4  # the hand on obstacles of at most 5000 N/m, far beyond any penetration

# Offsets inside one node's block (numba kernels read these module constants).
POSITION, VELOCITY, ERROR = 0, 3, 6
NODE_BLOCK = 9


@dataclass(frozen=True)
class ObservationLayout:
    """Slices of the observation for k nodes and the optional extras, in this order:
    obstacles (centre, radius: 4 per obstacle slot), contact wrench at the hand (force, 3),
    joint torques (nv), time in the episode (1), each obstacle's cost of pressing (1 per
    slot)."""

    n_nodes: int
    n_obstacles: int = 0  # obstacle slots observed (0: off)
    contact_force: bool = False
    joint_torques: int = 0  # number of joints observed (0: off)
    episode_time: bool = False
    obstacle_cost: int = 0  # obstacle slots whose cost of pressing is observed (0: off)

    def position(self, node: int) -> slice:
        return self._node(node, POSITION)

    def velocity(self, node: int) -> slice:
        return self._node(node, VELOCITY)

    def error(self, node: int) -> slice:
        return self._node(node, ERROR)

    @property
    def end_effector(self) -> int:
        return self.n_nodes - 1

    @property
    def target(self) -> slice:
        start = NODE_BLOCK * self.n_nodes
        return slice(start, start + 3)

    @property
    def core_size(self) -> int:
        """Length of the eq. 5 part."""
        return NODE_BLOCK * self.n_nodes + 3

    @property
    def obstacles(self) -> slice:
        start = self.core_size
        return slice(start, start + 4 * self.n_obstacles)

    @property
    def contact(self) -> slice:
        start = self.obstacles.stop
        return slice(start, start + (3 if self.contact_force else 0))

    @property
    def torques(self) -> slice:
        start = self.contact.stop
        return slice(start, start + self.joint_torques)

    @property
    def time(self) -> slice:
        start = self.torques.stop
        return slice(start, start + (1 if self.episode_time else 0))

    @property
    def obstacle_costs(self) -> slice:
        start = self.time.stop
        return slice(start, start + self.obstacle_cost)

    @property
    def size(self) -> int:
        return self.obstacle_costs.stop

    def bounds(self, torque_limit_nm: np.ndarray, position_noise_m: float = 0.0,
               velocity_noise_m_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of every entry: physical bounds, wide enough for any state the env
        returns (an episode ends before a joint exceeds its unstable speed) and for 10 sigma
        of sensor noise."""
        high = np.empty(self.size)
        for node in range(self.n_nodes):
            high[self.position(node)] = WORKSPACE_M + 10 * position_noise_m
            high[self.velocity(node)] = NODE_SPEED_M_S + 10 * velocity_noise_m_s
            high[self.error(node)] = 2 * WORKSPACE_M + 10 * position_noise_m
        high[self.target] = WORKSPACE_M
        high[self.obstacles] = WORKSPACE_M  # centres; radii are far below it
        high[self.contact] = CONTACT_FORCE_N
        high[self.torques] = torque_limit_nm[: self.joint_torques]
        high[self.time] = 1.0
        high[self.obstacle_costs] = 1.0  # log10(cost) / 2 of costs in [0.01, 100]
        low = -high
        low[self.obstacles][3::4] = 0.0
        low[self.time] = 0.0
        return low, high

    def names(self, node_names: tuple[str, ...]) -> list[str]:
        """A name per entry, e.g. ``p_E.x``, ``v_4.z``, ``e_6.y``, ``p_tar.x``."""
        if len(node_names) != self.n_nodes:
            raise ValueError(f"need {self.n_nodes} node names, got {node_names}")
        axes = ("x", "y", "z")
        names = []
        for n in node_names:
            names += [f"{q}_{n}.{a}" for q in ("p", "v", "e") for a in axes]
        names += [f"p_tar.{a}" for a in axes]
        for k in range(self.n_obstacles):
            names += [f"obstacle{k}.{a}" for a in axes] + [f"obstacle{k}.radius"]
        if self.contact_force:
            names += [f"f_hand.{a}" for a in axes]
        names += [f"tau_{j + 1}" for j in range(self.joint_torques)]
        if self.episode_time:
            names.append("t")
        names += [f"obstacle{k}.cost" for k in range(self.obstacle_cost)]
        return names

    def _node(self, node: int, offset: int) -> slice:
        if not -self.n_nodes <= node < self.n_nodes:
            raise IndexError(f"node {node} of {self.n_nodes}")
        start = NODE_BLOCK * (node % self.n_nodes) + offset
        return slice(start, start + 3)


@njit(cache=True)
def write_observation(position, velocity, reference, target, obs_out):  # pragma: no cover
    """The eq. 5 part of the observation from node kinematics and references; returns the
    end-effector error |p_tar - p_E| [m]."""
    k = position.shape[0]
    for i in range(k):
        base = NODE_BLOCK * i
        for c in range(3):
            obs_out[base + POSITION + c] = position[i, c]
            obs_out[base + VELOCITY + c] = velocity[i, c]
            obs_out[base + ERROR + c] = reference[i, c] - position[i, c]
    error2 = 0.0
    for c in range(3):
        obs_out[NODE_BLOCK * k + c] = target[c]
        error2 += (target[c] - position[k - 1, c]) ** 2
    return float(np.sqrt(error2))


@njit(cache=True)
def observe(
    site_xpos, site_ids, site_chain, xaxis, xanchor, qvel, reference, target,
    position_out, velocity_out, jacobian_out, obs_out,
):  # pragma: no cover - numba
    """Node kinematics and the observation of eq. 5; returns the end-effector error [m]."""
    node_kinematics(site_xpos, site_ids, site_chain, xaxis, xanchor, qvel,
                    position_out, velocity_out, jacobian_out)
    return write_observation(position_out, velocity_out, reference, target, obs_out)
