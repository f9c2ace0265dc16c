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

__all__ = ["NODE_BLOCK", "ERROR", "POSITION", "VELOCITY", "ObservationLayout"]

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
