"""The study behind ``avmc reproduce``: the paper's experiments as a graph of typed jobs.

Methods, each trained with the same step budget and seeds:

* ``ppo``        conventional RL (PPO on eq. 9);
* ``lyapunov``   PPO + the Lyapunov constraint;
* ``advisor``    PPO + the advisor, 3 refinement stages;
* ``ours``       Lyapunov PPO + the advisor, 3 stages (the paper's method).

``ppo`` and ``ours`` run on E, 6-E and 4-6-E; the ablation adds ``lyapunov`` and ``advisor`` on
4-6-E. Every policy and the two baselines are evaluated on the same held-out scenarios (eval
stream, seed 0); the advisor's feedback uses another stream (seed 1000 + training seed), so it
never sees them. The (alpha, beta) heatmaps hold alpha, beta of ``ours``' 4-6-E policy (seed 0)
at each grid value while it adapts the gains; at ``full`` scale policies are also retrained with
alpha, beta fixed per cell.

Job ids are made by the job classes only (:attr:`TrainJob.id`, ...); the report finds a job's
result by asking :class:`Study` for the job, never by spelling its id.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from avmc.envs.families import family_settings
from avmc.envs.reach import CROSS_TIME_S
from avmc.envs.readings import DEFAULT_READING, READINGS, reading_settings
from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.fixed_gains import shipped_best_fixed_digest
from avmc.experiments.jobs import Job, job_dir, read_result
from avmc.experiments.start import DEFAULT_START
from avmc.experiments.sweeps import SweepJob

__all__ = ["CONFIGURATIONS", "DEFAULT_TASK", "EVAL_SEED", "METHODS", "SCALES", "EvalJob",
           "EvalResult", "HeatmapJob", "HeatmapResult", "OptimumJob", "OptimumResult", "Scale",
           "Study", "StudySettings", "TEXT_CONFIGURATION", "TEXTS", "TrainJob", "TrainResult",
           "VideoJob", "policy_folder", "study_advisor"]

CONFIGURATIONS = ("E", "6-E", "4-6-E")
METHODS = {"ppo": ("ppo", False), "lyapunov": ("lyapunov-ppo", False),
           "advisor": ("ppo", True), "ours": ("lyapunov-ppo", True)}
REFINED = tuple(m for m, (_, refined) in METHODS.items() if refined)
BASELINES = ("hand-tuned", "best-fixed")
STAGES = (1, 2, 3)
EVAL_SEED = 0
HEATMAP_CONFIGURATION = "4-6-E"
# the paper's task (Sec. 3.1): "approach randomized targets while prioritizing safety by
# avoiding extremely nearby obstacles of varying stiffness"
DEFAULT_TASK = ("Approach the randomised target while prioritising safety: avoid pressing hard "
                "on the obstacle of varying stiffness right next to it.")
# "From text to behaviour": one scene (the paper's: a compliant obstacle beside the target),
# one text per priority, each refined on TEXT_CONFIGURATION with the study's seeds
TEXTS = {
    "safety": "A person's hand rests right beside the target: never press on it, even if the "
              "reach takes longer.",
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


SCALES = {
    "smoke": Scale("smoke", (0,), 3 * 1024, 3, (0.0, 0.5, 1.0), 2, False, rollout_steps=1024,
                   n_envs=4, schedule_trials=3, schedule_episodes_per_trial=2,
                   certify_episodes=1, certify_states=20, start_trials=3, start_episodes=2),
    "quick": Scale("quick", (0, 1), 184_320, 20, (0.0, 0.25, 0.5, 0.75, 1.0), 10, False),
    "full": Scale("full", (0, 1, 2, 3, 4), 300_000, 50, (0.0, 0.25, 0.5, 0.75, 1.0), 20, True,
                  schedule_trials=400, schedule_episodes_per_trial=16, certify_episodes=10,
                  certify_states=1000),
}


@dataclass(frozen=True)
class Family:
    """A task family for the headroom of adaptation: env settings (on top of the study's), the
    configuration, the gain laws tried, and whether policies are trained in it (the paper's
    family reuses the study's own 4-6-E policies)."""

    env: dict
    configuration: str
    laws: tuple[str, ...]
    train: bool


FAMILIES = {  # envs/families.py
    "paper": Family(family_settings("paper"), "4-6-E",
                    ("constant", "distance", "distance-speed", "time", "contact"), False),
    "fragile": Family(family_settings("fragile"), "E",
                      ("constant", "fragility", "distance-fragility"), True),
}
FAMILY_METHODS = ("ppo", "ours")


@dataclass(frozen=True)
class StudySettings:
    """What the study is run with besides its scale."""

    llm: str = "offline"
    task: str = DEFAULT_TASK
    llm_model: str | None = None
    llm_base_url: str | None = None
    reading: str = DEFAULT_READING  # envs/readings.py
    env: dict = field(default_factory=dict)  # other env settings every job uses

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


# ----------------------------------------------------------------------------- jobs
EPISODE_KEYS = ("final_error_m", "reach_time_s", "peak_force_n", "episode_return", "success",
                "oscillation_count")


def policy_folder(root: Path, train: str, stage: int | None) -> Path:
    """The run folder of a training job's policy (a refined job's stage, by default 3)."""
    base = job_dir(root, train)
    return base / "refine" / f"stage-{stage or 3}" if (base / "refine").exists() else base / "run"


@dataclass(frozen=True)
class TrainJob(Job):
    """One training run (ppo, lyapunov) or one 3-stage refinement (advisor, ours)."""

    kind = "train"
    Result = TrainResult

    method: str
    configuration: str
    seed: int
    steps: int
    rollout_steps: int
    n_envs: int
    eval_episodes: int  # held-out episodes the advisor's feedback is computed on
    env: dict = field(default_factory=dict)
    advisor: dict | None = None  # llm, task, model, base_url, prompt (refined methods)
    coordination_override: tuple[float, ...] | None = None
    family: str = "paper"  # the task family (FAMILIES); its env settings are in ``env``
    start_from: str | None = None  # a ScheduleJob whose constant action the policy starts at
    # a refinement's Stage 1 start: (mode, trials, episodes) of experiments/refine.StageStart
    stage_start: tuple[str, int, int] = ("config", 0, 0)
    text: str | None = None  # a TEXTS name: a "text to behaviour" run of that text

    @property
    def id(self) -> str:
        if self.coordination_override is not None:
            return "train/fixed-ab/" + "-".join(f"{c:g}" for c in self.coordination_override)
        family = "" if self.family == "paper" else f"{self.family}/"
        text = "" if self.text is None else f"text-{self.text}/"
        return f"train/{family}{text}{self.method}/{self.configuration}/seed-{self.seed}"

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.start_from,) if self.start_from else ()

    def run(self, folder: Path, root: Path) -> TrainResult:
        from avmc.rl.config import build_config
        from avmc.rl.train import train_run

        algo, refined = METHODS[self.method]
        env = {**self.env, "configuration": self.configuration}
        if self.coordination_override is not None:
            env["coordination_override"] = tuple(self.coordination_override)
        start = {}
        if self.start_from is not None:  # the best constant gains of this family
            tuned = read_result(root, ScheduleJob.of_id(self.start_from))
            start = {"initial_action": tuple(c[0] for c in tuned.coefficients)}
        config = build_config({"algo": algo, "seed": self.seed, "total_steps": self.steps,
                               "rollout_steps": self.rollout_steps, "n_envs": self.n_envs,
                               "eval_every": 10**9, "eval_episodes": 2,
                               "checkpoint_every": 10 * self.rollout_steps, "env": env, **start})
        if not refined:
            status = train_run(folder / "run", config, resume=(folder / "run").exists())
            return TrainResult(policy=str(folder / "run"), steps=status["num_timesteps"])
        from avmc.experiments.refine import StageStart, refine

        a = self.advisor or {}
        results = refine(folder / "refine", config, len(STAGES), a["task"],
                         study_advisor(a, config.env), eval_episodes=self.eval_episodes,
                         eval_seed=1000 + self.seed, log=lambda *_: None,
                         start=StageStart(*self.stage_start))
        return TrainResult(
            policy=str(folder / "refine" / f"stage-{STAGES[-1]}"),
            steps=int(sum(r.steps for r in results)),
            advisor=[{"stage": r.stage, "backend": r.call.backend, "fallback": r.call.fallback,
                      "labels": r.call.parsed().present(), "weights": r.call.guidance["weights"]}
                     for r in results])


def study_advisor(advisor: dict, env):
    """The advisor of a study's ``advisor`` settings (llm, model, base_url) for ``env``."""
    from avmc.llm.advisors import make_advisor
    from avmc.llm.shaping import gain_limits

    return make_advisor(advisor["llm"], gain_limits(env.gain_box()), model=advisor.get("model"),
                        base_url=advisor.get("base_url"))


class OptimumResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    guidance: dict
    search: dict
    controllers: dict[str, dict]


@dataclass(frozen=True)
class OptimumJob(Job):
    """How far a task text moves the best constant gains (experiments/optimum.py): Stage 1's
    Guidance for the text, eq. 9's best-fixed and the shaped optimum, held-out."""

    kind = "optimum"
    Result = OptimumResult

    name: str  # a TEXTS name, or "task": the study's own task
    task: str
    configuration: str
    trials: int
    episodes_per_trial: int
    episodes: int  # held-out
    env: dict = field(default_factory=dict)
    advisor: dict | None = None

    @property
    def id(self) -> str:
        return f"optimum/{self.name}/{self.configuration}"

    @classmethod
    def of_id(cls, job_id: str) -> OptimumJob:
        """A stand-in with the id only, to read a finished job's result by its id."""
        _, name, configuration = job_id.split("/")
        return cls(name, "", configuration, 0, 0, 0)

    def run(self, folder: Path, root: Path) -> OptimumResult:
        from avmc.envs.reach import EnvConfig
        from avmc.experiments.optimum import diagnose_guidance

        env = EnvConfig(**{**self.env, "configuration": self.configuration})
        call = study_advisor(self.advisor or {}, env).advise(self.task, None, 1)
        call.save(folder / "advisor.json")
        record = diagnose_guidance(call.parsed(), env, self.trials, self.episodes_per_trial,
                                   self.episodes, search_seed=EVAL_SEED + 1, eval_seed=EVAL_SEED)
        return OptimumResult(**record)


@dataclass(frozen=True)
class EvalJob(Job):
    """Held-out evaluation of a baseline or of a training job's policy (metrics.json,
    traces.npz) and the per-episode values the report tests."""

    kind = "eval"
    Result = EvalResult

    configuration: str
    episodes: int
    env: dict = field(default_factory=dict)
    baseline: str | None = None
    train: str | None = None  # the TrainJob id
    stage: int | None = None
    gains_digest: str | None = None  # the shipped best-fixed gains this evaluation used
    shaped_by: str | None = None  # an OptimumJob: also score R^LLM under its Guidance

    @property
    def id(self) -> str:
        if self.baseline is not None:
            return f"eval/{self.baseline}/{self.configuration}"
        suffix = f"/stage-{self.stage}" if self.stage else ""
        return "eval/" + self.train.removeprefix("train/") + suffix

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(j for j in (self.train, self.shaped_by) if j)

    def run(self, folder: Path, root: Path) -> EvalResult:
        factory, env_config = source_policy(root, self.baseline, self.train, self.stage,
                                            self.configuration, self.env)
        result = evaluate(factory, env_config, self.episodes, EVAL_SEED, policy_needs_env=True)
        result.save(folder)
        episodes = {k: result.values(k) for k in EPISODE_KEYS}
        if self.shaped_by is not None:
            from avmc.envs.reach import EnvConfig
            from avmc.experiments.optimum import mean_stiffness_e, shaped_returns
            from avmc.llm.guidance import Guidance

            optimum = read_result(root, OptimumJob.of_id(self.shaped_by))
            n = EnvConfig(**env_config).n_nodes
            episodes["shaped_return"] = shaped_returns(result, Guidance(**optimum.guidance), n)
            episodes["kp_e_mean_n_per_m"] = mean_stiffness_e(result, n)
        return EvalResult(summary=result.summary.to_dict(), episodes=episodes)


def source_policy(root: Path, baseline: str | None, train: str | None, stage: int | None,
                  configuration: str, env: dict):
    """(policy factory taking the env, env config) of a baseline or a training job's policy."""
    if baseline is not None:
        from avmc.experiments.controllers import resolve_controller

        controller = resolve_controller(baseline, configuration, env)
        return controller.factories[0], controller.env_config
    from avmc.rl.policy import load_policy

    policy, config = load_policy(policy_folder(root, train, stage))
    return (lambda env: policy), config["env"]


class ScheduleResult(EvalResult):
    law: str
    coefficients: list[list[float]]
    train_mean_return: float


@dataclass(frozen=True)
class ScheduleJob(Job):
    """A gain law (experiments/schedules.py) tuned on training scenarios like best-fixed, then
    evaluated on the held-out ones: how much adapting the gains can gain in a task family."""

    kind = "schedule"
    Result = ScheduleResult

    family: str
    law: str
    configuration: str
    trials: int
    episodes_per_trial: int
    episodes: int  # held-out
    env: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"schedule/{self.family}/{self.law}"

    @classmethod
    def of_id(cls, job_id: str) -> ScheduleJob:
        """A stand-in with the id only, to read a finished job's result by its id."""
        _, family, law = job_id.split("/")
        return cls(family, law, "", 0, 0, 0)

    @property
    def needs(self) -> tuple[str, ...]:  # a richer law starts where the constant one ended
        return () if self.law == "constant" else (f"schedule/{self.family}/constant",)

    def run(self, folder: Path, root: Path) -> ScheduleResult:
        from avmc.experiments.schedules import law_env, tune_gain_law

        settings = {**self.env, "configuration": self.configuration}
        start = None
        if self.law != "constant":
            constant = read_result(root, ScheduleJob.of_id(self.needs[0]))
            start = np.array([c[0] for c in constant.coefficients])
        law, record = tune_gain_law(self.law, settings, self.trials, EVAL_SEED + 1,
                                    self.episodes_per_trial, start=start)
        result = evaluate(law, law_env(self.law, settings), self.episodes, EVAL_SEED)
        result.save(folder)
        return ScheduleResult(summary=result.summary.to_dict(),
                              episodes={k: result.values(k) for k in EPISODE_KEYS},
                              law=self.law, coefficients=record["coefficients"],
                              train_mean_return=record["train_mean_return"])


class CertifyResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    candidates: dict[str, dict]
    rollout_region_share: float
    workspace_region_share: float
    n_rollout_transitions: int
    n_workspace_states: int


@dataclass(frozen=True)
class CertifyJob(Job):
    """The certificate checks (rl/certificate.py) of one trained policy."""

    kind = "certify"
    Result = CertifyResult

    train: str
    episodes: int
    states: int
    stage: int | None = None
    cross_time_s: float = CROSS_TIME_S  # eps of the strict energy candidate

    @property
    def id(self) -> str:
        return "certify/" + self.train.removeprefix("train/")

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.train,)

    def run(self, folder: Path, root: Path) -> CertifyResult:
        from dataclasses import asdict

        from avmc.experiments.plots import plot_certificate
        from avmc.rl.certificate import certify_run

        report, _, _ = certify_run(policy_folder(root, self.train, self.stage), folder,
                                   self.episodes, self.states, EVAL_SEED,
                                   cross_time_s=self.cross_time_s)
        plot_certificate(report, folder / "certificate.png")
        record = asdict(report)
        record.pop("workspace_samples")
        return CertifyResult(**record)


@dataclass(frozen=True)
class HeatmapJob(Job):
    """Return, final error and F_rep over the (alpha, beta) grid: one policy with alpha, beta
    held at each cell (``train``), or one policy trained per cell (``cells``)."""

    kind = "heatmap"
    Result = HeatmapResult

    grid: tuple[float, ...]
    episodes: int
    train: str | None = None
    cells: tuple[str, ...] = ()

    @property
    def id(self) -> str:
        return "heatmap/retrained" if self.cells else "heatmap/held"

    @property
    def needs(self) -> tuple[str, ...]:
        return self.cells or (self.train,)

    def run(self, folder: Path, root: Path) -> HeatmapResult:
        from avmc.rl.policy import load_policy

        n = len(self.grid)
        out = {k: np.full((n, n), np.nan) for k in ("return", "final_error_m", "peak_force_n")}
        for i, alpha in enumerate(self.grid):
            for j, beta in enumerate(self.grid):
                source = (policy_folder(root, self.cells[i * n + j], None) if self.cells
                          else policy_folder(root, self.train, STAGES[-1]))
                policy, config = load_policy(source)
                env = {**config["env"], "coordination_override": (alpha, beta)}
                s = evaluate(policy, env, self.episodes, EVAL_SEED).summary
                out["return"][i, j] = s.episode_return.mean
                out["final_error_m"][i, j] = s.final_error_m.mean
                out["peak_force_n"][i, j] = s.peak_force_n.mean
        return HeatmapResult(grid=list(self.grid), **{k: v.tolist() for k, v in out.items()})


@dataclass(frozen=True)
class VideoJob(Job):
    """One held-out episode rendered to MP4."""

    kind = "video"
    Result = VideoResult

    name: str
    configuration: str
    env: dict = field(default_factory=dict)
    baseline: str | None = None
    train: str | None = None
    stage: int | None = None

    @property
    def id(self) -> str:
        return f"video/{self.name}"

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.train,) if self.train else ()

    def run(self, folder: Path, root: Path) -> VideoResult:
        from avmc.envs.reach import ReachEnv
        from avmc.evaluation.video import render_episode, write_video
        from avmc.robot.scenario import sample_scenarios

        factory, env_config = source_policy(root, self.baseline, self.train, self.stage,
                                            self.configuration, self.env)
        env = ReachEnv(**env_config, render_mode="rgb_array")
        scenario = sample_scenarios(1, EVAL_SEED, "eval", env.distribution)[0]
        frames, error = render_episode(env, factory(env), scenario)
        env.close()
        path = write_video(frames, folder / "episode.mp4")
        return VideoResult(video=str(path), final_error_m=error)


# ----------------------------------------------------------------------------- the study
@dataclass(frozen=True)
class Study:
    """Every job of a study at one scale, and where each result is."""

    scale: Scale
    settings: StudySettings = StudySettings()

    @property
    def runs(self) -> list[tuple[str, str]]:
        """(method, configuration) of every training."""
        runs = [(m, c) for m in ("ppo", "ours") for c in CONFIGURATIONS]
        return runs + [(m, HEATMAP_CONFIGURATION) for m in ("lyapunov", "advisor")]

    def train(self, method: str, configuration: str, seed: int,
              coordination_override: tuple[float, ...] | None = None) -> TrainJob:
        from avmc.llm.advisors import PROMPT_VERSION

        s, scale = self.settings, self.scale
        advisor = ({"llm": s.llm, "task": s.task, "model": s.llm_model,
                    "base_url": s.llm_base_url, "prompt": PROMPT_VERSION}
                   if METHODS[method][1] else None)
        stage_start = (("shaped-optimum", scale.start_trials, scale.start_episodes)
                       if METHODS[method][1] else ("config", 0, 0))
        return TrainJob(method, configuration, seed, scale.steps, scale.rollout_steps,
                        scale.n_envs, scale.eval_episodes, s.env_config, advisor,
                        coordination_override, stage_start=stage_start)

    def text_train(self, text: str, seed: int) -> TrainJob:
        """``ours`` refined on TEXT_CONFIGURATION under one of TEXTS instead of the study's."""
        job = self.train("ours", TEXT_CONFIGURATION, seed)
        return replace(job, advisor={**job.advisor, "task": TEXTS[text]}, text=text)

    def optimum(self, text: str) -> OptimumJob:
        """eq. 9's and the text's shaped best constant gains (the diagnosis of a text); "task":
        the study's own task, on the configuration of its heatmaps."""
        s, scale = self.settings, self.scale
        advisor = self.text_train("safety", scale.seeds[0]).advisor
        task, configuration = ((s.task, HEATMAP_CONFIGURATION) if text == "task"
                               else (TEXTS[text], TEXT_CONFIGURATION))
        return OptimumJob(text, task, configuration, scale.start_trials, scale.start_episodes,
                          scale.eval_episodes * len(scale.seeds), s.env_config,
                          {**advisor, "task": task})

    def text_evaluation(self, text: str, seed: int) -> EvalJob:
        """Held-out evaluation of a text's final policy, scored under eq. 9 and its R^LLM."""
        return EvalJob(TEXT_CONFIGURATION, self.scale.eval_episodes, self.settings.env_config,
                       train=self.text_train(text, seed).id, stage=STAGES[-1],
                       shaped_by=self.optimum(text).id)

    def text_jobs(self) -> list[Job]:
        """"From text to behaviour": per text, its optimum job, trainings and evaluations."""
        jobs: list[Job] = [self.optimum("task")]
        for text in TEXTS:
            jobs.append(self.optimum(text))
            for seed in self.scale.seeds:
                jobs += [self.text_train(text, seed), self.text_evaluation(text, seed)]
        return jobs

    def evaluation(self, method: str, configuration: str, seed: int | None = None,
                   stage: int | None = None) -> EvalJob:
        """The held-out evaluation of a baseline (``seed`` unused) or of one trained seed."""
        env = self.settings.env_config
        if method in BASELINES:
            digest = (shipped_best_fixed_digest(self.settings.reading, configuration)
                      if method == "best-fixed" else None)
            return EvalJob(configuration, self.scale.eval_episodes * len(self.scale.seeds), env,
                           baseline=method, gains_digest=digest)
        return EvalJob(configuration, self.scale.eval_episodes, env,
                       train=self.train(method, configuration, seed).id, stage=stage)

    def evaluations(self, method: str, configuration: str, stage: int | None = None
                    ) -> list[EvalJob]:
        """All evaluations pooled for a method: one for a baseline, one per seed otherwise;
        a refined method's final stage unless ``stage`` says otherwise."""
        if method in BASELINES:
            return [self.evaluation(method, configuration)]
        if method in REFINED:
            stage = stage or STAGES[-1]
        return [self.evaluation(method, configuration, s, stage) for s in self.scale.seeds]

    def heatmap(self, retrained: bool = False) -> HeatmapJob | None:
        grid = tuple(self.scale.heatmap_grid)
        if not retrained:
            source = self.train("ours", HEATMAP_CONFIGURATION, self.scale.seeds[0]).id
            return HeatmapJob(grid, self.scale.heatmap_episodes, train=source)
        if not self.scale.retrain_heatmap:
            return None
        cells = tuple(j.id for j in self.heatmap_cells())
        return HeatmapJob(grid, self.scale.heatmap_episodes, cells=cells)

    def heatmap_cells(self) -> list[TrainJob]:
        if not self.scale.retrain_heatmap:
            return []
        grid = self.scale.heatmap_grid
        return [self.train("lyapunov", HEATMAP_CONFIGURATION, 0, (a, b)) for a in grid
                for b in grid]

    def videos(self) -> list[VideoJob]:
        seed, env = self.scale.seeds[0], self.settings.env_config
        return [VideoJob("hand-tuned-4-6-E", "4-6-E", env, baseline="hand-tuned"),
                VideoJob("ours-4-6-E", "4-6-E", env,
                         train=self.train("ours", "4-6-E", seed).id, stage=STAGES[-1]),
                VideoJob("ours-E", "E", env, train=self.train("ours", "E", seed).id,
                         stage=STAGES[-1])]

    def jobs(self) -> list[Job]:
        """Every training, evaluation, heatmap and video job."""
        jobs: list[Job] = []
        for method, configuration in self.runs:
            for seed in self.scale.seeds:
                jobs.append(self.train(method, configuration, seed))
                stages = STAGES if METHODS[method][1] else (None,)
                jobs += [self.evaluation(method, configuration, seed, s) for s in stages]
        jobs += [self.evaluation(b, c) for b in BASELINES for c in CONFIGURATIONS]
        jobs += self.heatmap_cells()
        jobs += [h for h in (self.heatmap(), self.heatmap(retrained=True)) if h is not None]
        jobs += self.videos()
        jobs += self.sweeps()
        jobs += self.schedules()
        for family in FAMILIES:
            for method in FAMILY_METHODS:
                for seed in self.scale.seeds:
                    if FAMILIES[family].train:
                        jobs.append(self.family_train(family, method, seed))
                        jobs.append(self.family_evaluation(family, method, seed))
        jobs += self.certifications()
        jobs += self.text_jobs()
        return jobs

    def schedules(self) -> list[ScheduleJob]:
        """Every gain law of every family, tuned and evaluated (the headroom table)."""
        scale = self.scale
        return [ScheduleJob(name, law, family.configuration, scale.schedule_trials,
                            scale.schedule_episodes_per_trial,
                            scale.eval_episodes * len(scale.seeds),
                            {**self.settings.env_config, **family.env})
                for name, family in FAMILIES.items() for law in family.laws]

    def schedule(self, family: str, law: str) -> ScheduleJob:
        return next(j for j in self.schedules() if j.family == family and j.law == law)

    def family_train(self, family: str, method: str, seed: int) -> TrainJob:
        """A policy trained in a task family, starting at its tuned constant gains."""
        f = FAMILIES[family]
        job = self.train(method, f.configuration, seed)
        return replace(job, env={**job.env, **f.env}, family=family,
                       start_from=self.schedule(family, "constant").id)

    def family_evaluation(self, family: str, method: str, seed: int) -> EvalJob:
        train = self.family_train(family, method, seed)
        return EvalJob(train.configuration, self.scale.eval_episodes, train.env, train=train.id,
                       stage=STAGES[-1] if METHODS[method][1] else None)

    def family_evaluations(self, family: str, method: str) -> list[EvalJob]:
        """A method's held-out evaluations in a family (the study's own for "paper")."""
        if not FAMILIES[family].train:
            return self.evaluations(method, FAMILIES[family].configuration)
        return [self.family_evaluation(family, method, s) for s in self.scale.seeds]

    def certifications(self) -> list[CertifyJob]:
        """The certificate checks of ours and of the Lyapunov ablation (4-6-E, first seed)."""
        seed = self.scale.seeds[0]
        return [CertifyJob(self.train(method, HEATMAP_CONFIGURATION, seed).id,
                           self.scale.certify_episodes, self.scale.certify_states,
                           STAGES[-1] if METHODS[method][1] else None)
                for method in ("ours", "lyapunov")]

    def sweeps(self) -> list[SweepJob]:
        """The fixed-gain mechanism sweep of every reading (experiments/sweeps.py)."""
        env = {k: v for k, v in self.settings.env.items()
               if k not in ("node_reference", "torque_term")}
        return [SweepJob(reading, self.scale.heatmap_episodes, env) for reading in READINGS]

    def result(self, root: Path, job: Job):
        """The validated result of ``job`` in the study folder ``root``, or None."""
        return read_result(root, job)


def _earlier_wall_time_s(path: Path) -> float:
    """The wall time of the invocations before this one (0 for a new or unreadable record): a
    resumed or rerun study reports the time of all of them."""
    import json

    try:
        record = json.loads(path.read_text())
        return float(record.get("wall_time_total_s", record["manifest"]["wall_time_s"]))
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0


def reproduce(out: Path, study: Study, executor: str = "local", workers: int = 2,
              ray_address: str | None = None, log=print) -> Path:
    """Run (or continue) the whole study into ``out`` and write its REPORT.md."""
    import time

    from avmc.evaluation.manifest import manifest
    from avmc.evaluation.records import prepare_output_dir, write_json
    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.report import write_report

    if study.settings.llm == "openai":
        from avmc.llm.advisors import require_api_key

        require_api_key()  # before any job starts
    out = prepare_output_dir(Path(out), "study folder")
    earlier_s = _earlier_wall_time_s(out / "study.json")
    start = time.perf_counter()
    summary = run_jobs(study.jobs(), out, executor, workers, ray_address, log=log)
    wall = time.perf_counter() - start
    write_json(out / "study.json", {
        "scale": study.scale.__dict__, "settings": study.settings.__dict__,
        "executor": executor, "jobs": summary.__dict__, "manifest": manifest(None, wall),
        "wall_time_total_s": earlier_s + wall})
    report = write_report(out, study, summary, wall, earlier_s + wall)
    log(f"{len(summary.done)} jobs run, {len(summary.skipped)} skipped, "
        f"{len(summary.failed)} failed in {wall / 60:.1f} min -> {report}")
    return report
