"""The reward of one physics step (eq. 9) and the names of its terms.

    R = -|p_E - p_tar|^2 - lambda_tau |tau|^2 - lambda_F F_rep^2                      (eq. 9)

``torque_term`` says which torque is charged: ``total`` (tau of eq. 4, gravity torque included:
the literal reading) or ``task`` (tau_task of eq. 3 only); both are reported, so that every
reading can be scored from one trace. In the ``fragile`` family each obstacle's force is counted
at its own cost c_k: F_rep = sum_k sqrt(c_k) |F_k| (envs/families.py).
"""

from __future__ import annotations

import numpy as np

__all__ = ["HELD_SUMS", "RECORDED_TERMS", "REWARD_TERMS", "ZERO_TERMS", "reach_reward"]

# every term in a step's ``info``: the charged torque term, and what each reading would charge
REWARD_TERMS = ("reward_error", "reward_torque", "reward_torque_total", "reward_torque_task",
                "reward_force")
# what an episode trace records (the charged torque term is one of the two readings')
RECORDED_TERMS = ("reward_error", "reward_torque_total", "reward_torque_task", "reward_force")
# what a held action (``control_every`` > 1) sums over its physics steps: all of them
HELD_SUMS = REWARD_TERMS
ZERO_TERMS = dict.fromkeys(REWARD_TERMS, 0.0)  # an aborted step's terms


def reach_reward(error_m: float, squared_torques: tuple[float, float], force_rep_n: float,
                 obstacle_force_n, cost_scale: np.ndarray | None, lambda_torque: float,
                 lambda_force: float, charge_total_torque: bool) -> tuple[float, dict]:
    """(R of eq. 9, its terms by name) from the step's end-effector error [m], the squared
    norms (|tau|^2, |tau_task|^2) [N^2 m^2], F_rep [N] and, with ``cost_scale`` (the fragile
    family's c_k), each obstacle's |F_k| [N]."""
    reward_error = -error_m * error_m
    torque_total = -lambda_torque * float(squared_torques[0])
    torque_task = -lambda_torque * float(squared_torques[1])
    reward_torque = torque_total if charge_total_torque else torque_task
    if cost_scale is not None:  # each obstacle's force counted at its own cost
        weighted = float(np.sqrt(cost_scale) @ np.asarray(obstacle_force_n))
        reward_force = -lambda_force * weighted**2
    else:
        reward_force = -lambda_force * force_rep_n**2
    terms = {"reward_error": reward_error,
             "reward_torque": reward_torque,  # the charged one: ``torque_term``
             "reward_torque_total": torque_total,
             "reward_torque_task": torque_task,
             "reward_force": reward_force}
    return reward_error + reward_torque + reward_force, terms  # eq. 9
