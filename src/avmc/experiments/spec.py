"""The study's specification: what ``avmc reproduce`` runs and what its results hold.

Methods, configurations, stages, seeds and scales; the task texts; the task families; the
study's settings; the typed results of its jobs. :mod:`avmc.experiments.study` builds the jobs
from these, :mod:`avmc.experiments.report` reads their results by them; neither imports the
other's internals for them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from avmc.control.configuration import CONFIGURATIONS, DEFAULT_CONFIGURATION
from avmc.envs.families import family_settings
from avmc.envs.readings import DEFAULT_READING, reading_settings
from avmc.experiments.start import DEFAULT_START

# env settings as a job's spec holds them: part of an EnvConfig, as JSON (a job's identity is
# the hash of its spec, so it stays the sparse form the study wrote); jobs turn it into an
# EnvConfig when they run
EnvJSON = dict

__all__ = ["EnvJSON", "BASELINES", "CONFIGURATIONS", "DEFAULT_TASK", "EPISODE_KEYS", "EVAL_SEED",
           "FAMILIES", "FAMILY_METHODS", "HEATMAP_CONFIGURATION", "METHODS", "REFINED",
           "SCALES", "STAGES", "TEXTS", "TEXT_CONFIGURATION", "CertifyResult", "EvalResult",
           "Family", "HeatmapResult", "OptimumResult", "Scale", "ScheduleResult",
           "StudySettings", "TrainResult", "VideoResult"]

METHODS = {"ppo": ("ppo", False), "lyapunov": ("lyapunov-ppo", False),
           "advisor": ("ppo", True), "ours": ("lyapunov-ppo", True)}
REFINED = tuple(m for m, (_, refined) in METHODS.items() if refined)
BASELINES = ("hand-tuned", "best-fixed")
STAGES = (1, 2, 3)
EVAL_SEED = 0
HEATMAP_CONFIGURATION = DEFAULT_CONFIGURATION  # the (alpha, beta) heatmaps, the ablation
# the paper's task (Sec. 3.1): "approach randomized targets while prioritizing safety by
# avoiding extremely nearby obstacles of varying stiffness"
DEFAULT_TASK = ("Approach the randomised target while prioritising safety: avoid pressing hard "
                "on the obstacle of varying stiffness right next to it.")
# "From text to behaviour": one scene (the paper's: a compliant obstacle beside the target),
# one text per priority, each refined on TEXT_CONFIGURATION with the study's seeds; the
# safety text is the paper's own task, so its refinements are the study's own `ours` on E
# (trained once: a second safety text read to the same Guidance and trained it again)
TEXTS = {
    "safety": DEFAULT_TASK,
    "compliance": "Keep the arm soft and compliant: low stiffness, no rigid or jerky motion "
                  "near the target.",
    "efficiency": "Reach the target as fast as possible; bumping the foam block next to it is "
                  "harmless.",
}
TEXT_CONFIGURATION = "E"


@dataclass(frozen=True)
class Scale:
    name: str
    seeds: tuple[int, ...]
    steps: int  # per training run (all stages together)
    eval_episodes: int
    heatmap_grid: tuple[float, ...]
    heatmap_episodes: int
    retrain_heatmap: bool
    rollout_steps: int = 2048
    n_envs: int = 8
    # the headroom of adaptation (experiments/schedules.py) and the certificate checks
    schedule_trials: int = 100
    schedule_episodes_per_trial: int = 8
    certify_episodes: int = 3
    certify_states: int = 200
    # the shaped-optimum search a refinement's Stage 1 starts from (experiments/refine.py)
    start_trials: int = DEFAULT_START.trials
    start_episodes: int = DEFAULT_START.episodes
    # one policy for every text (experiments/conditioned_report.py): its start pool's CMA-ES
    # trials and scenarios per anchor Guidance, and the report texts' own shaped optima
    # (trials; 0: not searched, the pool's optimum is their reference)
    conditioned_pool_trials: int = 30
    conditioned_pool_episodes: int = 24
    conditioned_guidances: int = 512  # sampled Guidances distilled, and regression steps
    conditioned_fit_steps: int = 10_000
    conditioned_optimum_trials: int = DEFAULT_START.trials
    simplex_resolution: int = 10


SCALES = {
    "smoke": Scale("smoke", (0,), 3 * 1024, 3, (0.0, 0.5, 1.0), 2, False, rollout_steps=1024,
                   n_envs=4, schedule_trials=3, schedule_episodes_per_trial=2,
                   certify_episodes=1, certify_states=20, start_trials=3, start_episodes=2,
                   conditioned_pool_trials=2, conditioned_pool_episodes=2,
                   conditioned_guidances=16, conditioned_fit_steps=200,
                   conditioned_optimum_trials=0, simplex_resolution=2),
    "quick": Scale("quick", (0, 1), 184_320, 20, (0.0, 0.25, 0.5, 0.75, 1.0), 10, False,
                   conditioned_pool_trials=15, conditioned_pool_episodes=12,
                   conditioned_optimum_trials=0),
    "full": Scale("full", (0, 1, 2, 3, 4), 300_000, 50, (0.0, 0.25, 0.5, 0.75, 1.0), 20, True,
                  schedule_trials=400, schedule_episodes_per_trial=16, certify_episodes=10,
                  certify_states=1000),
}


@dataclass(frozen=True)
class Family:
    """A task family for the headroom of adaptation: env settings (on top of the study's), the
    configuration, the gain laws tried, the methods trained in it (none: the paper's family
    reuses the study's own 4-6-E policies) and whether its section reports stability per
    episode (overshoot, oscillations, settling, the energy along the trajectory)."""

    env: EnvJSON
    configuration: str
    laws: tuple[str, ...]
    methods: tuple[str, ...] = ()
    stability: bool = False

    @property
    def train(self) -> bool:
        return bool(self.methods)


FAMILIES = {  # envs/families.py
    "paper": Family(family_settings("paper"), HEATMAP_CONFIGURATION,
                    ("constant", "distance", "distance-speed", "time", "contact")),
    "fragile": Family(family_settings("fragile"), "E",
                      ("constant", "fragility", "distance-fragility"), ("ppo", "ours")),
    # where adapting can go wrong: Lyapunov PPO beside PPO, the paper's best-fixed beside the
    # family's own (the study's "Dynamic family: stability" section)
    "dynamic": Family(family_settings("dynamic"), HEATMAP_CONFIGURATION,
                      ("constant", "distance"), ("ppo", "lyapunov", "ours"), stability=True),
}
# the learned rows of the headroom table, in this order, where a family trains them
FAMILY_METHODS = ("ppo", "lyapunov", "ours")


@dataclass(frozen=True)
class StudySettings:
    """What the study is run with besides its scale."""

    llm: str = "offline"
    task: str = DEFAULT_TASK
    llm_model: str | None = None
    llm_base_url: str | None = None
    reading: str = DEFAULT_READING  # envs/readings.py
    env: EnvJSON = field(default_factory=dict)  # other env settings every job uses

    def __post_init__(self) -> None:
        reading_settings(self.reading)  # an unknown name fails here, before any job

    @property
    def env_config(self) -> dict:
        """The env settings of every job: the reading's, then the explicit ones."""
        return {**reading_settings(self.reading), **self.env}


# ----------------------------------------------------------------------------- results
class TrainResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    policy: str
    steps: int
    advisor: list[dict] | None = None


class EvalResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    summary: dict[str, dict]
    episodes: dict[str, list[float | None]]

    def values(self, key: str) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in self.episodes[key]], dtype=float)


class HeatmapResult(BaseModel):
    model_config = ConfigDict(extra="allow", populate_by_name=True)

    grid: list[float]
    episode_return: list[list[float | None]] = Field(alias="return")
    final_error_m: list[list[float | None]]
    peak_force_n: list[list[float | None]]

    def cells(self, key: str) -> np.ndarray:
        """A (alpha, beta) grid of one metric; key as in metrics.json ("return", ...)."""
        values = self.episode_return if key == "return" else getattr(self, key)
        return np.array([[np.nan if v is None else v for v in row] for row in values],
                        dtype=float)


class VideoResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    video: str
    final_error_m: float | None


class OptimumResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    guidance: dict
    search: dict
    controllers: dict[str, dict]


class ScheduleResult(EvalResult):
    law: str
    coefficients: list[list[float]]
    train_mean_return: float


class CertifyResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    candidates: dict[str, dict]
    rollout_region_share: float
    workspace_region_share: float
    n_rollout_transitions: int
    n_workspace_states: int


EPISODE_KEYS = ("final_error_m", "reach_time_s", "peak_force_n", "episode_return", "success",
                "oscillation_count", "overshoot_m", "unstable", "settling_time_s")
