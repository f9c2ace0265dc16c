"""Where each node's spring pulls: the readings of eq. 1.

Eq. 1 writes every node's energy against the same target, E_i = 1/2 Kp_i |p_tar - p_i|^2. Read
literally, links 4 and 6 are pulled to the point the end-effector should reach, which they can
never reach together with it; their springs stay loaded and drag the elbow and the wrist toward
the target (and the obstacle beside it). The paper's text leaves room for other readings, and a
reference implementation offers them (docs/design-choices.md says which is the default and why):

* ``shared``  (literal eq. 1): r_i = p_tar for every node;
* ``posture``: links 4 and 6 are sprung to their own positions at the episode's start pose (a
  posture spring that holds the arm's shape), only E is pulled to p_tar;
* ``ik``: links 4 and 6 are sprung to where they are when the arm reaches p_tar, from an
  inverse-kinematics solution that starts at the start pose (:func:`avmc.robot.kinematics
  .reach_configuration`); every spring is then relaxed at the same goal configuration.

References are fixed for an episode: :meth:`NodeReferences.at_reset` computes them once, and
:meth:`NodeReferences.after_target_change` again where the target jumps within it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import mujoco
import numpy as np

from avmc.errors import InputError
from avmc.robot.kinematics import reach_configuration

__all__ = ["NODE_REFERENCES", "NodeReference", "NodeReferences"]

NodeReference = Literal["shared", "posture", "ik"]
NODE_REFERENCES: tuple[str, ...] = get_args(NodeReference)


@dataclass
class NodeReferences:
    """The reference points r_i (k, 3) of one configuration's nodes under a reading."""

    node_reference: str  # one of NODE_REFERENCES
    site_ids: np.ndarray  # (k,) the nodes' sites, end-effector last

    def __post_init__(self) -> None:
        if self.node_reference not in NODE_REFERENCES:
            raise InputError(f"unknown node reference {self.node_reference!r}; allowed: "
                             f"{', '.join(NODE_REFERENCES)}")
        self._scratch: mujoco.MjData | None = None

    def at_reset(self, model: mujoco.MjModel, data: mujoco.MjData,
                 target_m: np.ndarray) -> np.ndarray:
        """r_i for the episode that starts in ``data``'s state (kinematics up to date)."""
        k = self.site_ids.size
        references = np.empty((k, 3))
        references[:] = target_m
        if self.node_reference == "posture":
            references[:-1] = data.site_xpos[self.site_ids[:-1]]
        elif self.node_reference == "ik" and k > 1:
            if self._scratch is None:
                self._scratch = mujoco.MjData(model)
            scratch = self._scratch
            q_goal = reach_configuration(model, scratch, int(self.site_ids[-1]), target_m,
                                         np.array(data.qpos))
            scratch.qpos[:] = q_goal
            mujoco.mj_kinematics(model, scratch)
            references[:-1] = scratch.site_xpos[self.site_ids[:-1]]
        return references

    def after_target_change(self, model: mujoco.MjModel, data: mujoco.MjData,
                            target_m: np.ndarray, references: np.ndarray) -> np.ndarray:
        """r_i once the target has moved to ``target_m`` within an episode: E's is the new
        target; a posture spring keeps its point; ``shared`` and ``ik`` are computed anew
        (``ik`` from the arm's state now)."""
        if self.node_reference == "posture":
            moved = references.copy()
            moved[-1] = target_m
            return moved
        return self.at_reset(model, data, target_m)
