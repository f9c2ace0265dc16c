"""Task families, by name: env settings on top of a reading (docs/training.md, "Is there
anything to adapt?").

=========  ====================================================================
family     what changes
=========  ====================================================================
paper      nothing: the paper's task (one obstacle of random stiffness)
fragile    each obstacle's cost of being pressed (x lambda_F in eq. 9) drawn per
           episode log-uniform in 0.01-100 and observed: the best gains differ
           from episode to episode
=========  ====================================================================
"""

from __future__ import annotations

from avmc.errors import InputError

__all__ = ["FAMILY_SETTINGS", "family_settings"]

FAMILY_SETTINGS: dict[str, dict] = {
    "paper": {},
    "fragile": {"obstacle_cost_range": (0.01, 100.0), "observe_obstacle_cost": True},
}


def family_settings(name: str) -> dict:
    """The env settings of a task family; InputError naming the families there are."""
    try:
        return dict(FAMILY_SETTINGS[name])
    except KeyError:
        raise InputError(f"unknown task family {name!r}; allowed: "
                         f"{', '.join(FAMILY_SETTINGS)}") from None
