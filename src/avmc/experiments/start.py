"""Where a refinement's Stage 1 starts (experiments/refine.py), as light data: the CLI reads its
defaults without loading the training stack."""

from __future__ import annotations

from dataclasses import dataclass

from avmc.errors import InputError

__all__ = ["CONDITIONED_LEARNING_RATE", "CONDITIONED_STEPS", "DEFAULT_START",
           "REFINE_FROM_CONDITIONED_STEPS", "START_MODES", "StageStart"]

# a conditioned run's defaults (docs/conditioned.md, "What PPO adds"): the distilled start does
# the work, so by default it is the policy (0 PPO steps; --steps N fine-tunes). At the paper's
# 3e-4 PPO walked away from the start within 25 updates (a safety-first text's Kp_E 112 -> 292
# N/m on one seed of three) and lost shaped return on every seed over 1 M steps; at 3e-5 it
# stays near it, improves nothing measurable in 512 000 steps, and backs away from K* on a
# compliance text (Kp_E 113 -> ~80 N/m in 51 200 steps: below its optimum's interval on one
# seed of three)
CONDITIONED_STEPS = 0
CONDITIONED_LEARNING_RATE = 3e-5
# refine --start RUN: three stages of a fine-tune of the conditioned policy at its own rate
REFINE_FROM_CONDITIONED_STEPS = 3 * 20 * 2048

# "conditioned" is not a command-line word: ``refine --start RUN`` names the run instead
START_MODES = ("shaped-optimum", "config")


@dataclass(frozen=True)
class StageStart:
    """Where Stage 1's policy starts: the shaped optimum (and the budget of its search), the
    training config's initial action, or a conditioned policy (``policy``: its run folder,
    ``avmc train --conditioned``) held at each stage's Guidance."""

    mode: str = "shaped-optimum"
    trials: int = 60  # CMA-ES trials
    episodes: int = 32  # training scenarios per trial (contact is rare: 8 is too noisy)
    policy: str | None = None  # mode "conditioned": the conditioned run's folder

    def __post_init__(self) -> None:
        if self.mode not in (*START_MODES, "conditioned"):
            raise InputError(f"unknown start {self.mode!r}; allowed: {', '.join(START_MODES)} "
                             f"or a conditioned run's folder")
        if (self.mode == "conditioned") != (self.policy is not None):
            raise InputError("a conditioned start names its run folder, and only it does")
        if self.mode == "shaped-optimum" and (self.trials < 1 or self.episodes < 1):
            raise InputError("the shaped-optimum search needs >= 1 trial and >= 1 episode")


DEFAULT_START = StageStart()
