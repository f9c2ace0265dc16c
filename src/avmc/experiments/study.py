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

from avmc.envs.config import EnvConfig
from avmc.envs.reach import CROSS_TIME_S
from avmc.envs.readings import READINGS
from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.fixed_gains import shipped_best_fixed_digest
from avmc.experiments.jobs import Job, job_dir, read_result
from avmc.experiments.spec import (
    BASELINES,
    CONFIGURATIONS,
    DEFAULT_TASK,
    EPISODE_KEYS,
    EVAL_SEED,
    FAMILIES,
    HEATMAP_CONFIGURATION,
    METHODS,
    REFINED,
    SCALES,
    STAGES,
    TEXT_CONFIGURATION,
    TEXTS,
    CertifyResult,
    EnvJSON,
    EvalResult,
    HeatmapResult,
    OptimumResult,
    Scale,
    ScheduleResult,
    StudySettings,
    TrainResult,
    VideoResult,
)
from avmc.experiments.sweeps import SweepJob
from avmc.rl.run import MODEL_FILE, stage_folder

__all__ = ["CONFIGURATIONS", "DEFAULT_TASK", "EVAL_SEED", "METHODS", "SCALES", "EvalJob",
           "EvalResult", "HeatmapJob", "HeatmapResult", "OptimumJob", "OptimumResult", "Scale",
           "Study", "StudySettings", "TEXT_CONFIGURATION", "TEXTS", "TrainJob", "TrainResult",
           "VideoJob", "policy_folder", "study_advisor"]


def policy_folder(root: Path, train: str, stage: int | None) -> Path:
    """The run folder of a training job's policy (a refined job's stage, by default 3)."""
    base = job_dir(root, train)
    if (base / "refine").exists():
        return stage_folder(base / "refine", stage or STAGES[-1])
    return base / "run"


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
    env: EnvJSON = field(default_factory=dict)
    advisor: dict | None = None  # llm, task, model, base_url, prompt (refined methods)
    coordination_override: tuple[float, ...] | None = None
    family: str = "paper"  # the task family (FAMILIES); its env settings are in ``env``
    start_from: str | None = None  # a ScheduleJob whose constant action the policy starts at
    # a refinement's Stage 1 start: (mode, trials, episodes) of experiments/refine.StageStart
    stage_start: tuple[str, int, int] = ("config", 0, 0)
    text: str | None = None  # a TEXTS name: a "text to behaviour" run of that text
    # an OptimumJob whose shaped optimum a refinement's Stage 1 starts at, if it was searched
    # under Stage 1's Guidance (else the refinement searches its own)
    start_search: str | None = None

    @property
    def id(self) -> str:
        if self.coordination_override is not None:
            return "train/fixed-ab/" + "-".join(f"{c:g}" for c in self.coordination_override)
        family = "" if self.family == "paper" else f"{self.family}/"
        text = "" if self.text is None else f"text-{self.text}/"
        return f"train/{family}{text}{self.method}/{self.configuration}/seed-{self.seed}"

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(j for j in (self.start_from, self.start_search) if j)

    def missing(self, root: Path) -> str | None:
        model = policy_folder(root, self.id, None) / MODEL_FILE
        return None if model.exists() else f"{model.relative_to(root)} is gone"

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
        from avmc.experiments.optimum import stage_one_start
        from avmc.experiments.refine import StageStart, refine

        a = self.advisor or {}
        searched = None
        if self.start_search is not None:
            optimum = read_result(root, OptimumJob.of_id(self.start_search))
            searched = stage_one_start(optimum.model_dump(), self.start_search)
        results = refine(folder / "refine", config, len(STAGES), a["task"],
                         study_advisor(a, config.env), eval_episodes=self.eval_episodes,
                         eval_seed=1000 + self.seed, log=lambda *_: None,
                         start=StageStart(*self.stage_start), searched=searched)
        return TrainResult(
            policy=str(stage_folder(folder / "refine", STAGES[-1])),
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
    env: EnvJSON = field(default_factory=dict)
    advisor: dict | None = None
    family: str = "paper"  # the task family (FAMILIES); its env settings are in ``env``
    start_from: str | None = None  # a ScheduleJob: the family's best constant gains (eq. 9)

    @property
    def id(self) -> str:
        family = "" if self.family == "paper" else f"{self.family}/"
        return f"optimum/{family}{self.name}/{self.configuration}"

    @classmethod
    def of_id(cls, job_id: str) -> OptimumJob:
        """A stand-in with the id only, to read a finished job's result by its id."""
        *family, name, configuration = job_id.split("/")[1:]
        return cls(name, "", configuration, 0, 0, 0, family=family[0] if family else "paper")

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.start_from,) if self.start_from else ()

    def run(self, folder: Path, root: Path) -> OptimumResult:
        from avmc.experiments.optimum import diagnose_guidance

        env = EnvConfig(**{**self.env, "configuration": self.configuration})
        best_fixed = None
        if self.start_from is not None:
            tuned = read_result(root, ScheduleJob.of_id(self.start_from))
            best_fixed = np.array([c[0] for c in tuned.coefficients])
        call = study_advisor(self.advisor or {}, env).advise(self.task, None, 1)
        call.save(folder / "advisor.json")
        record = diagnose_guidance(call.parsed(), env, self.trials, self.episodes_per_trial,
                                   self.episodes, search_seed=EVAL_SEED + 1, eval_seed=EVAL_SEED,
                                   best_fixed=best_fixed)
        return OptimumResult(**record)


@dataclass(frozen=True)
class EvalJob(Job):
    """Held-out evaluation of a baseline or of a training job's policy (metrics.json,
    traces.npz) and the per-episode values the report tests."""

    kind = "eval"
    Result = EvalResult

    configuration: str
    episodes: int
    env: EnvJSON = field(default_factory=dict)
    baseline: str | None = None
    train: str | None = None  # the TrainJob id
    stage: int | None = None
    gains_digest: str | None = None  # the shipped best-fixed gains this evaluation used
    shaped_by: str | None = None  # an OptimumJob: also score R^LLM under its Guidance
    family: str = "paper"  # a baseline's task family (FAMILIES); its settings are in ``env``

    @property
    def id(self) -> str:
        if self.baseline is not None:
            family = "" if self.family == "paper" else f"{self.family}/"
            return f"eval/{family}{self.baseline}/{self.configuration}"
        suffix = f"/stage-{self.stage}" if self.stage else ""
        return "eval/" + self.train.removeprefix("train/") + suffix

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(j for j in (self.train, self.shaped_by) if j)

    def run(self, folder: Path, root: Path) -> EvalResult:
        factory, env = source_policy(root, self.baseline, self.train, self.stage,
                                     EnvConfig(**{**self.env,
                                                  "configuration": self.configuration}))
        result = evaluate(factory, env, self.episodes, EVAL_SEED, policy_needs_env=True)
        result.save(folder)
        episodes = {k: result.values(k) for k in EPISODE_KEYS}
        if self.shaped_by is not None:
            from avmc.experiments.optimum import mean_stiffness_e, shaped_returns
            from avmc.llm.guidance import Guidance

            optimum = read_result(root, OptimumJob.of_id(self.shaped_by))
            n = env.n_nodes
            episodes["shaped_return"] = shaped_returns(result, Guidance(**optimum.guidance), n)
            episodes["kp_e_mean_n_per_m"] = mean_stiffness_e(result, n)
        return EvalResult(summary=result.summary.to_dict(), episodes=episodes)


def source_policy(root: Path, baseline: str | None, train: str | None, stage: int | None,
                  env: EnvConfig) -> tuple:
    """(policy factory taking the env, EnvConfig) of a baseline in ``env`` or of a training
    job's policy in its own env."""
    if baseline is not None:
        from avmc.evaluation.fixed_gains import fixed_gain_factory

        return fixed_gain_factory(baseline, env)[0], env
    from avmc.rl.run import TrainedRun

    run = TrainedRun.open(policy_folder(root, train, stage))
    policy = run.policy()
    return (lambda _: policy), run.env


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
    env: EnvJSON = field(default_factory=dict)
    # the constant law of the paper's task in the study's own env *is* the shipped best-fixed
    # (`avmc tune-baseline`, the same objective and more trials): its digest, and no search
    gains_digest: str | None = None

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

        settings = EnvConfig(**{**self.env, "configuration": self.configuration})
        start = None
        if self.law != "constant":
            constant = read_result(root, ScheduleJob.of_id(self.needs[0]))
            start = np.array([c[0] for c in constant.coefficients])
        if self.gains_digest is not None and self.law == "constant":
            law, record = shipped_constant_law(settings)
        else:
            law, record = tune_gain_law(self.law, settings, self.trials, EVAL_SEED + 1,
                                        self.episodes_per_trial, start=start)
        result = evaluate(law, law_env(self.law, settings), self.episodes, EVAL_SEED)
        result.save(folder)
        return ScheduleResult(summary=result.summary.to_dict(),
                              episodes={k: result.values(k) for k in EPISODE_KEYS},
                              law=self.law, coefficients=record["coefficients"],
                              train_mean_return=record["train_mean_return"])


def shipped_constant_law(settings: EnvConfig):
    """The constant gain law at the shipped best-fixed action of ``settings``' reading and
    configuration, and its record (as ``tune_gain_law`` writes one, without a search)."""
    from avmc.envs.reach import ReachEnv
    from avmc.evaluation.fixed_gains import fixed_gain_action, load_fixed_gains
    from avmc.experiments.schedules import GainLaw, law_env

    env = ReachEnv(config=law_env("constant", settings))
    shipped = load_fixed_gains(None, settings.configuration, settings.reading)
    action = fixed_gain_action(shipped, env.gain_box, "shipped best-fixed")
    law = GainLaw("constant", env.layout, np.asarray(action, dtype=float)[:, None])
    return law, {"train_mean_return": float(shipped["train_mean_return"]),
                 "shipped": shipped.get("command"), **law.record()}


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
        from avmc.rl.run import TrainedRun

        n = len(self.grid)
        out = {k: np.full((n, n), np.nan) for k in ("return", "final_error_m", "peak_force_n")}
        for i, alpha in enumerate(self.grid):
            for j, beta in enumerate(self.grid):
                source = (policy_folder(root, self.cells[i * n + j], None) if self.cells
                          else policy_folder(root, self.train, STAGES[-1]))
                run = TrainedRun.open(source)
                env = EnvConfig(**{**run.env.model_dump(), "coordination_override": (alpha, beta)})
                s = evaluate(run.policy(), env, self.episodes, EVAL_SEED).summary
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
    env: EnvJSON = field(default_factory=dict)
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
        from avmc.evaluation.video import render_held_out

        factory, env = source_policy(root, self.baseline, self.train, self.stage,
                                     EnvConfig(**{**self.env,
                                                  "configuration": self.configuration}))
        path, _, error = render_held_out(factory, env, EVAL_SEED, folder / "episode.mp4")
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

    def advisor(self, task: str | None = None) -> dict:
        """The advisor settings of a refined job (``task``: the study's own by default)."""
        from avmc.llm.advisors import PROMPT_VERSION

        s = self.settings
        return {"llm": s.llm, "task": s.task if task is None else task, "model": s.llm_model,
                "base_url": s.llm_base_url, "prompt": PROMPT_VERSION}

    def train(self, method: str, configuration: str, seed: int,
              coordination_override: tuple[float, ...] | None = None) -> TrainJob:
        """A training job; a refined method's Stage 1 starts at the shaped optimum of its
        configuration's OptimumJob, searched once for every seed and refined method."""
        s, scale = self.settings, self.scale
        refined = METHODS[method][1]
        stage_start = (("shaped-optimum", scale.start_trials, scale.start_episodes)
                       if refined else ("config", 0, 0))
        return TrainJob(method, configuration, seed, scale.steps, scale.rollout_steps,
                        scale.n_envs, scale.eval_episodes, s.env_config,
                        self.advisor() if refined else None, coordination_override,
                        stage_start=stage_start,
                        start_search=self.optimum("task", configuration).id if refined else None)

    def _is_task(self, text: str) -> bool:
        """Whether one of TEXTS is the study's own task (its jobs are then the study's)."""
        return text != "task" and TEXTS[text] == self.settings.task

    def text_train(self, text: str, seed: int) -> TrainJob:
        """``ours`` refined on TEXT_CONFIGURATION under one of TEXTS instead of the study's
        (the study's own training where the text is its task)."""
        job = self.train("ours", TEXT_CONFIGURATION, seed)
        if self._is_task(text):
            return job
        return replace(job, advisor=self.advisor(TEXTS[text]), text=text,
                       start_search=self.optimum(text).id)

    def optimum(self, text: str, configuration: str | None = None) -> OptimumJob:
        """eq. 9's and the text's shaped best constant gains (the diagnosis of a text, and the
        Stage 1 start of its refinements); "task": the study's own task, on ``configuration``
        (by default the configuration of its heatmaps)."""
        s, scale = self.settings, self.scale
        if self._is_task(text):
            text, configuration = "task", TEXT_CONFIGURATION
        task, configuration = ((s.task, configuration or HEATMAP_CONFIGURATION) if text == "task"
                               else (TEXTS[text], TEXT_CONFIGURATION))
        return OptimumJob(text, task, configuration, scale.start_trials, scale.start_episodes,
                          scale.eval_episodes * len(scale.seeds), s.env_config,
                          self.advisor(task))

    def text_evaluation(self, text: str, seed: int) -> EvalJob:
        """Held-out evaluation of a text's final policy, scored under eq. 9 and its R^LLM (the
        study's own evaluation where the text is its task)."""
        if self._is_task(text):
            return self.evaluation("ours", TEXT_CONFIGURATION, seed, STAGES[-1])
        return EvalJob(TEXT_CONFIGURATION, self.scale.eval_episodes, self.settings.env_config,
                       train=self.text_train(text, seed).id, stage=STAGES[-1],
                       shaped_by=self.optimum(text).id)

    def text_jobs(self) -> list[Job]:
        """"From text to behaviour": per text, its optimum job, trainings and evaluations."""
        jobs: list[Job] = [self.optimum("task", c) for c in CONFIGURATIONS]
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
        shaped = (self.optimum("task", configuration).id
                  if method == "ours" and configuration == TEXT_CONFIGURATION
                  and stage == STAGES[-1] else None)  # also a text's (the task's) evaluation
        return EvalJob(configuration, self.scale.eval_episodes, env,
                       train=self.train(method, configuration, seed).id, stage=stage,
                       shaped_by=shaped)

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
        c4 = HEATMAP_CONFIGURATION
        return [VideoJob(f"hand-tuned-{c4}", c4, env, baseline="hand-tuned"),
                VideoJob(f"ours-{c4}", c4, env,
                         train=self.train("ours", c4, seed).id, stage=STAGES[-1]),
                VideoJob("ours-E", "E", env, train=self.train("ours", "E", seed).id,
                         stage=STAGES[-1])]

    def jobs(self) -> list[Job]:
        """Every training, evaluation, heatmap and video job."""
        # the long chains first (the first ready job in this order runs first): listed last,
        # the texts' searches, trainings and the conditioned pair ran at the end with one
        # worker idle
        jobs: list[Job] = [self.conditioned_training(), self.conditioned_evaluation()]
        # the roots of the task families' chains (constant gains -> shaped optimum -> trainings)
        jobs += [self.schedule(name, "constant") for name, f in FAMILIES.items() if f.train]
        jobs += self.text_jobs()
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
        for name in FAMILIES:
            jobs += [j for j in self.family_jobs(name) if not isinstance(j, ScheduleJob)]
        jobs += self.certifications()
        unique: dict[str, Job] = {}
        for job in jobs:  # a text that is the study's own task names the study's jobs again
            if unique.setdefault(job.id, job) != job:
                raise RuntimeError(f"two different jobs are called {job.id}")
        return list(unique.values())

    def conditioned_training(self):
        """One policy for every text (``avmc train --conditioned``) on TEXT_CONFIGURATION."""
        from avmc.experiments.conditioned_report import ConditionedJob

        scale = self.scale
        return ConditionedJob(TEXT_CONFIGURATION, tuple(scale.seeds),
                              scale.conditioned_pool_trials, scale.conditioned_pool_episodes,
                              scale.conditioned_guidances, scale.conditioned_fit_steps,
                              self.settings.env_config)

    def conditioned_evaluation(self):
        """The conditioned policy on the study's texts and the report's, beside their optima
        (the study's texts': their OptimumJobs)."""
        from avmc.experiments.conditioned_report import ConditionedEvalJob

        scale = self.scale
        return ConditionedEvalJob(self.conditioned_training().id,
                                  tuple(self.optimum(t).id for t in TEXTS), scale.eval_episodes,
                                  scale.conditioned_optimum_trials, scale.start_episodes,
                                  scale.simplex_resolution)

    def family_jobs(self, name: str) -> list[Job]:
        """Every job of one task family: its gain laws, the shaped optimum its refined methods
        start at, its trainings and evaluations, and (where it reports stability) the paper's
        best-fixed in it and the certificate checks (``avmc reproduce --family NAME``)."""
        family = FAMILIES[name]
        jobs: list[Job] = [j for j in self.schedules() if j.family == name]
        if any(METHODS[m][1] for m in family.methods):
            jobs.append(self.family_optimum(name))
        for method in family.methods:
            for seed in self.scale.seeds:
                jobs.append(self.family_train(name, method, seed))
                jobs.append(self.family_evaluation(name, method, seed))
        if family.stability:
            jobs.append(self.family_baseline(name))
            jobs += self.family_certifications(name)
        return jobs

    def schedules(self) -> list[ScheduleJob]:
        """Every gain law of every family, tuned and evaluated (the headroom table); the
        paper family's constant law is the shipped best-fixed where the study's env is the
        one it was tuned in (a reading and nothing else)."""
        scale, s = self.scale, self.settings
        shipped = not s.env
        return [ScheduleJob(name, law, family.configuration, scale.schedule_trials,
                            scale.schedule_episodes_per_trial,
                            scale.eval_episodes * len(scale.seeds),
                            {**s.env_config, **family.env},
                            shipped_best_fixed_digest(s.reading, family.configuration)
                            if shipped and name == "paper" and law == "constant" else None)
                for name, family in FAMILIES.items() for law in family.laws]

    def schedule(self, family: str, law: str) -> ScheduleJob:
        return next(j for j in self.schedules() if j.family == family and j.law == law)

    def family_train(self, family: str, method: str, seed: int) -> TrainJob:
        """A policy trained in a task family, starting at its tuned constant gains."""
        f = FAMILIES[family]
        job = self.train(method, f.configuration, seed)
        return replace(job, env={**job.env, **f.env}, family=family,
                       start_from=self.schedule(family, "constant").id,
                       start_search=(self.family_optimum(family).id if job.start_search
                                     else None))

    def family_optimum(self, family: str) -> OptimumJob:
        """The study task's shaped optimum in a task family, searched from the family's tuned
        constant gains (the Stage 1 start of its refined trainings)."""
        f, job = FAMILIES[family], self.optimum("task", FAMILIES[family].configuration)
        return replace(job, env={**job.env, **f.env}, family=family,
                       start_from=self.schedule(family, "constant").id)

    def family_evaluation(self, family: str, method: str, seed: int) -> EvalJob:
        train = self.family_train(family, method, seed)
        return EvalJob(train.configuration, self.scale.eval_episodes, train.env, train=train.id,
                       stage=STAGES[-1] if METHODS[method][1] else None)

    def family_evaluations(self, family: str, method: str) -> list[EvalJob]:
        """A method's held-out evaluations in a family (the study's own for "paper"; none for
        a method the family does not train)."""
        if not FAMILIES[family].train:
            return self.evaluations(method, FAMILIES[family].configuration)
        if method not in FAMILIES[family].methods:
            return []
        return [self.family_evaluation(family, method, s) for s in self.scale.seeds]

    def family_baseline(self, family: str) -> EvalJob:
        """The paper family's best constant gains (the shipped best-fixed, in SI units) on the
        family's held-out scenarios: what the family does to the nominal gains."""
        f, scale = FAMILIES[family], self.scale
        env = {**self.settings.env_config, **f.env}
        digest = shipped_best_fixed_digest(self.settings.reading, f.configuration)
        job = EvalJob(f.configuration, scale.eval_episodes * len(scale.seeds), env,
                      baseline="best-fixed", gains_digest=digest)
        return replace(job, family=family)

    def family_certifications(self, family: str) -> list[CertifyJob]:
        """The certificate checks (and the energy along the trajectory) of every method
        trained in a family, every seed."""
        f, scale = FAMILIES[family], self.scale
        return [CertifyJob(self.family_train(family, m, s).id, scale.certify_episodes,
                           scale.certify_states, STAGES[-1] if METHODS[m][1] else None)
                for m in f.methods for s in scale.seeds]

    def certifications(self) -> list[CertifyJob]:
        """The certificate checks of ours and of the Lyapunov ablation (4-6-E, every seed)."""
        return [CertifyJob(self.train(method, HEATMAP_CONFIGURATION, seed).id,
                           self.scale.certify_episodes, self.scale.certify_states,
                           STAGES[-1] if METHODS[method][1] else None)
                for method in ("ours", "lyapunov") for seed in self.scale.seeds]

    def sweeps(self) -> list[SweepJob]:
        """The fixed-gain mechanism sweep of every reading (experiments/sweeps.py)."""
        env = {k: v for k, v in self.settings.env.items()
               if k not in ("node_reference", "torque_term")}
        return [SweepJob(reading, self.scale.heatmap_episodes, env) for reading in READINGS]

    def result(self, root: Path, job: Job):
        """The validated result of ``job`` in the study folder ``root``, or None."""
        return read_result(root, job)
