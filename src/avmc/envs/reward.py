"""The reward of one physics step (eq. 9) and the names of its terms.

    R = -|p_E - p_tar|^2 - lambda_tau |tau|^2 - lambda_F F_rep^2                      (eq. 9)

``torque_term`` says which torque is charged: ``total`` (tau of eq. 4, gravity torque included:
the literal reading) or ``task`` (tau_task of eq. 3 only); both are reported, so that every
reading can be scored from one trace. In the ``fragile`` family each obstacle's force is counted
at its own cost c_k: F_rep = sum_k sqrt(c_k) |F_k| (envs/families.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["HELD_SUMS", "RECORDED_TERMS", "REWARD_TERMS", "ZERO_TERMS", "named_terms",
           "reach_reward", "step_reward"]

# every term in a step's ``info``: the charged torque term, and what each reading would charge
REWARD_TERMS = ("reward_error", "reward_torque", "reward_torque_total", "reward_torque_task",
                "reward_force")
# what an episode trace records (the charged torque term is one of the two readings')
RECORDED_TERMS = ("reward_error", "reward_torque_total", "reward_torque_task", "reward_force")
# what a held action (``control_every`` > 1) sums over its physics steps: all of them
HELD_SUMS = REWARD_TERMS
ZERO_TERMS = dict.fromkeys(REWARD_TERMS, 0.0)  # an aborted step's terms


@njit(cache=True)
def step_reward(error, norms, force, per_obstacle, sqrt_cost, settings, terms_out
                ):  # pragma: no cover - numba
    """Eq. 9: the reward, and into ``terms_out`` the error, total-torque, task-torque and force
    terms (RECORDED_TERMS' order), from the error [m], (|tau|^2, |tau_task|^2), F_rep [N] and
    each obstacle's |F_k| [N] with sqrt(c_k). ``settings``: (lambda_tau, lambda_F, 1 to charge
    the total torque, 1 to weigh each obstacle's force by its cost, 2.0). F^2 is pow(F, 2.0),
    as the reward computed in Python was (Python's ``F**2`` is libm's pow, 1 ulp off F * F on
    ~0.1 % of values): the exponent is read at run time, so that LLVM does not fold it into a
    product, and every reward stays what it was."""
    lambda_torque, lambda_force = settings[0], settings[1]
    reward_error = -error * error
    torque_total = -lambda_torque * norms[0]
    torque_task = -lambda_torque * norms[1]
    reward_torque = torque_total if settings[2] > 0.0 else torque_task
    if settings[3] > 0.0:
        weighted = 0.0
        for k in range(per_obstacle.shape[0]):
            weighted += sqrt_cost[k] * per_obstacle[k]
        reward_force = -lambda_force * weighted ** settings[4]
    else:
        reward_force = -lambda_force * force ** settings[4]
    terms_out[0], terms_out[1] = reward_error, torque_total
    terms_out[2], terms_out[3] = torque_task, reward_force
    return reward_error + reward_torque + reward_force  # eq. 9


def reach_reward(error_m: float, squared_torques: tuple[float, float], force_rep_n: float,
                 obstacle_force_n, cost_scale: np.ndarray | None, lambda_torque: float,
                 lambda_force: float, charge_total_torque: bool) -> tuple[float, dict]:
    """(R of eq. 9, its terms by name) from the step's end-effector error [m], the squared
    norms (|tau|^2, |tau_task|^2) [N^2 m^2], F_rep [N] and, with ``cost_scale`` (the fragile
    family's c_k), each obstacle's |F_k| [N]: :func:`step_reward`, which the compiled step
    calls (envs/loop.py)."""
    weighted = cost_scale is not None
    terms = np.empty(len(RECORDED_TERMS))
    reward = step_reward(
        float(error_m), np.asarray(squared_torques, dtype=float), float(force_rep_n),
        np.asarray(obstacle_force_n, dtype=float).reshape(-1),
        np.sqrt(cost_scale) if weighted else np.zeros(0),
        np.array([lambda_torque, lambda_force, float(charge_total_torque), float(weighted),
                  2.0]), terms)
    return reward, named_terms(terms, charge_total_torque)


def named_terms(terms: np.ndarray, charge_total_torque: bool) -> dict[str, float]:
    """:func:`step_reward`'s terms (RECORDED_TERMS' order) by name, the charged torque term
    (``reward_torque``) among them: what a step's ``info`` carries (REWARD_TERMS)."""
    error, torque_total, torque_task, force = terms.tolist()
    return {"reward_error": error,
            "reward_torque": torque_total if charge_total_torque else torque_task,
            "reward_torque_total": torque_total,
            "reward_torque_task": torque_task,
            "reward_force": force}
