"""Task families, by name: env settings on top of a reading (docs/training.md, "Is there
anything to adapt?").

=========  ====================================================================
family     what changes
=========  ====================================================================
paper      nothing: the paper's task (one obstacle of random stiffness)
fragile    each obstacle's cost of being pressed (x lambda_F in eq. 9) drawn per
           episode log-uniform in 0.01-100 and observed: the best gains differ
           from episode to episode
dynamic    where adapting can go wrong: within an episode the target jumps and
           the obstacle enters toward the path; an actuation delay, a payload
           and joint friction that the controller does not compensate and the
           policy is not shown; damping allowed down to 0.5 N s/m (docs/
           training.md, "The dynamic family": the ranges and why)
=========  ====================================================================
"""

from __future__ import annotations

from avmc.errors import InputError

__all__ = ["FAMILY_SETTINGS", "family_settings"]

FAMILY_SETTINGS: dict[str, dict] = {
    "paper": {},
    "fragile": {"obstacle_cost_range": (0.01, 100.0), "observe_obstacle_cost": True},
    "dynamic": {
        "motion": {"target_jump_s": (1.0, 1.5), "target_jump_distance_m": (0.10, 0.25),
                   "obstacle_entry_distance_m": (0.10, 0.20),
                   "obstacle_entry_speed_m_s": (0.05, 0.25), "obstacle_entry_start_s": (0.0, 1.0)},
        "disturbances": {"actuation_delay_steps": (0, 12), "payload_range_kg": (0.0, 2.0),
                         "joint_friction_nm": 0.2},
        "damping_range_n_s_per_m": (0.5, 120.0),
    },
}


def family_settings(name: str) -> dict:
    """The env settings of a task family; InputError naming the families there are."""
    try:
        return dict(FAMILY_SETTINGS[name])
    except KeyError:
        raise InputError(f"unknown task family {name!r}; allowed: "
                         f"{', '.join(FAMILY_SETTINGS)}") from None
