"""Where a refinement's Stage 1 starts (experiments/refine.py), as light data: the CLI reads its
defaults without loading the training stack."""

from __future__ import annotations

from dataclasses import dataclass

from avmc.errors import InputError

__all__ = ["DEFAULT_START", "START_MODES", "StageStart"]

START_MODES = ("shaped-optimum", "config")


@dataclass(frozen=True)
class StageStart:
    """Where Stage 1's policy starts, and the budget of the shaped-optimum search."""

    mode: str = "shaped-optimum"
    trials: int = 60  # CMA-ES trials
    episodes: int = 32  # training scenarios per trial (contact is rare: 8 is too noisy)

    def __post_init__(self) -> None:
        if self.mode not in START_MODES:
            raise InputError(f"unknown start {self.mode!r}; allowed: {', '.join(START_MODES)}")
        if self.mode == "shaped-optimum" and (self.trials < 1 or self.episodes < 1):
            raise InputError("the shaped-optimum search needs >= 1 trial and >= 1 episode")


DEFAULT_START = StageStart()
