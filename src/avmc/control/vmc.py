"""Virtual Model Control: virtual spring-dampers at arm nodes, mapped to joint torques.

Each node i of a configuration carries a linear spring-damper between its point p_i and a
reference point r_i (paper eqs. 1-4):

    E_i      = 1/2 Kp_i |r_i - p_i|^2                       the spring's stored energy (eq. 1)
    F_i      = Kp_i (r_i - p_i) - Kd_i pdot_i               its force on the arm (eq. 2)
    tau_task = sum_i w_i J_i^T F_i                          Jacobian-transpose mapping (eq. 3)
    tau      = clip(tau_task + tau_g, -tau_max, tau_max)    gravity compensation, saturation (eq. 4)

with J_i the 3 x nv translational Jacobian of node i, w_i the configuration's weights and tau_g
the gravity torque that MuJoCo computes (``data.qfrc_gravcomp``; Coriolis excluded). The paper's
eq. 2 writes the gradient of the energy of eq. 1; the force it exerts *on the robot* is the
attractive one above. Which point r_i each node is pulled to is a reading of eq. 1, decided
once per episode by ``control/references.py`` (literally: r_i = p_tar for every node); the law
itself does not know. The weighted spring energy sum_i w_i E_i is the potential that the
passivity filter and the physical Lyapunov candidate account with: :func:`spring_energy` sits
beside the force so that both always describe the same spring.

The motors receive tau_task; MuJoCo adds tau_g and clamps the joint total to tau_max (see
``assets/panda.xml``), so the torque the arm feels is exactly the ``torque_nm`` computed here.
The law is a numba kernel (``vmc_torque``) so that the environment step stays cheap;
:class:`VirtualModelController` is its pure-function front: (model, data, gains, references) -> tau.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit

from avmc.control.configuration import NodeConfiguration, stick_breaking
from avmc.control.gains import VMCGains
from avmc.robot.kinematics import chain_mask, node_kinematics

__all__ = ["NodeKinematics", "VMCOutput", "VirtualModelController", "closed_loop_energy",
           "spring_energy",
           "spring_stretch2", "vmc_torque"]


@dataclass(slots=True)
class NodeKinematics:
    """Where the k nodes are and how they move (world frame)."""

    position_m: np.ndarray  # (k, 3) p_i
    velocity_m_s: np.ndarray  # (k, 3) pdot_i = J_i qdot
    jacobian: np.ndarray  # (3k, nv) J_i stacked row-wise


@dataclass(slots=True)
class VMCOutput:
    """What one controller evaluation computed (SI units, k nodes, nv joints)."""

    torque_nm: np.ndarray  # (nv,) tau, eq. 4
    task_torque_nm: np.ndarray  # (nv,) tau_task, eq. 3
    node_force_n: np.ndarray  # (k, 3) F_i, eq. 2
    weights: np.ndarray  # (k,) w_i
    squared_norms: np.ndarray  # (2,) |tau|^2, |tau_task|^2 [N^2 m^2] (what eq. 9 may charge)


@njit(cache=True)
def spring_stretch2(reference, position, i):  # pragma: no cover - numba
    """|r_i - p_i|^2 [m^2]: the squared stretch of node i's spring."""
    e2 = 0.0
    for c in range(3):
        d = reference[i, c] - position[i, c]
        e2 += d * d
    return e2


@njit(cache=True)
def spring_energy(weights, stiffness, reference, position):  # pragma: no cover - numba
    """Stored energy of the weighted virtual springs, sum_i w_i 1/2 Kp_i |r_i - p_i|^2 [J]
    (eq. 1)."""
    energy = 0.0
    for i in range(position.shape[0]):
        energy += 0.5 * weights[i] * stiffness[i] * spring_stretch2(reference, position, i)
    return energy


def closed_loop_energy(kinetic_j: float, weights: np.ndarray, stiffness_n_per_m: np.ndarray,
                       references_m: np.ndarray, positions_m: np.ndarray,
                       obstacle_energy_j: float, cross_time_s: float = 0.0,
                       velocities_m_s: np.ndarray | None = None) -> float:
    """The closed loop's stored energy [J]: the arm's kinetic energy, the weighted virtual
    springs (eq. 1) and the obstacles' penalty springs (gravity is compensated: it stores
    nothing). With ``cross_time_s`` = eps > 0 (and the nodes' velocities) it adds the cross term
    eps dU/dt = eps sum_i w_i Kp_i (p_i - r_i) . pdot_i of the springs' potential U: the strict
    Lyapunov function of PD control with gravity compensation (Koditschek 1984)."""
    springs = spring_energy(weights, stiffness_n_per_m, references_m, positions_m)
    energy = kinetic_j + springs + obstacle_energy_j
    if cross_time_s:
        stretch = positions_m - references_m  # p_i - r_i
        power = weights * stiffness_n_per_m * (stretch * velocities_m_s).sum(1)
        energy += cross_time_s * power.sum()  # eps dU/dt
    return float(energy)


@njit(cache=True)
def vmc_torque(
    position, velocity, jacobian, stiffness, damping, coordination, reference, gravity, limit,
    force_out, weights_out, task_out, torque_out, norms_out,
):  # pragma: no cover - numba
    """Eqs. 2-4 for k nodes; writes F_i, w_i, tau_task, tau and (|tau|^2, |tau_task|^2) into
    the *_out arrays."""
    stick_breaking(coordination, weights_out)
    nv = task_out.shape[0]
    task_out[:] = 0.0
    for i in range(position.shape[0]):
        for c in range(3):
            f = stiffness[i] * (reference[i, c] - position[i, c]) - damping[i] * velocity[i, c]
            force_out[i, c] = f  # eq. 2
            wf = weights_out[i] * f
            for j in range(nv):
                task_out[j] += jacobian[3 * i + c, j] * wf  # eq. 3
    norms_out[0] = 0.0
    norms_out[1] = 0.0
    for j in range(nv):
        torque_out[j] = min(max(task_out[j] + gravity[j], -limit[j]), limit[j])  # eq. 4
        norms_out[0] += torque_out[j] * torque_out[j]
        norms_out[1] += task_out[j] * task_out[j]


@dataclass(frozen=True)
class VirtualModelController:
    """A node configuration compiled against one MuJoCo model (site ids, chains, torque limit)."""

    configuration: NodeConfiguration
    site_ids: np.ndarray
    site_chain: np.ndarray
    torque_limit_nm: np.ndarray

    @classmethod
    def compile(
        cls, model: mujoco.MjModel, configuration: NodeConfiguration, torque_limit_nm: np.ndarray
    ) -> VirtualModelController:
        site_ids = np.array([model.site(s).id for s in configuration.sites], dtype=np.int64)
        limit = np.asarray(torque_limit_nm, dtype=float)
        if limit.shape != (model.nv,) or np.any(limit <= 0):
            raise ValueError(f"torque limit must be {model.nv} positive numbers, got {limit}")
        chain = chain_mask(model, model.site_bodyid[site_ids])
        return cls(configuration, site_ids, chain, limit)

    def node_kinematics(self, model: mujoco.MjModel, data: mujoco.MjData) -> NodeKinematics:
        """Positions, velocities and Jacobians of the nodes at the current state."""
        k = self.site_ids.size
        nodes = NodeKinematics(np.empty((k, 3)), np.empty((k, 3)), np.empty((3 * k, model.nv)))
        node_kinematics(data.site_xpos, self.site_ids, self.site_chain, data.xaxis, data.xanchor,
                        data.qvel, nodes.position_m, nodes.velocity_m_s, nodes.jacobian)
        return nodes

    def torque(
        self,
        nodes: NodeKinematics,
        gains: VMCGains,
        reference_m: np.ndarray,
        gravity_torque_nm: np.ndarray,
        out: VMCOutput | None = None,
    ) -> VMCOutput:
        """Eqs. 2-4 from node kinematics, gains, the nodes' reference points (k, 3) and the
        gravity torque tau_g (written into ``out`` when given, else into new arrays)."""
        if out is None:
            out = self.new_output()
        vmc_torque(nodes.position_m, nodes.velocity_m_s, nodes.jacobian, gains.stiffness_n_per_m,
                   gains.damping_n_s_per_m, gains.coordination, reference_m, gravity_torque_nm,
                   self.torque_limit_nm, out.node_force_n, out.weights, out.task_torque_nm,
                   out.torque_nm, out.squared_norms)
        return out

    def new_output(self) -> VMCOutput:
        k, nv = self.site_ids.size, self.torque_limit_nm.size
        return VMCOutput(np.empty(nv), np.empty(nv), np.empty((k, 3)), np.empty(k), np.empty(2))

    def __call__(
        self, model: mujoco.MjModel, data: mujoco.MjData, gains: VMCGains, reference_m: np.ndarray
    ) -> VMCOutput:
        """Joint torques for the current state of ``data`` (kinematics must be up to date);
        ``reference_m`` (k, 3), or one point (3,) that every node is pulled to."""
        reference = np.broadcast_to(np.asarray(reference_m, dtype=float),
                                    (self.site_ids.size, 3))
        return self.torque(self.node_kinematics(model, data), gains,
                           np.ascontiguousarray(reference), data.qfrc_gravcomp)
