"""The study (DESIGN.md "Experiments and report"): the job graph behind ``avmc reproduce``.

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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avmc.experiments.jobs import Job, job_dir

CONFIGURATIONS = ("E", "6-E", "4-6-E")
METHODS = {"ppo": ("ppo", False), "lyapunov": ("lyapunov-ppo", False),
           "advisor": ("ppo", True), "ours": ("lyapunov-ppo", True)}
EVAL_SEED = 0
HEATMAP_CONFIGURATION = "4-6-E"
MODULE = "avmc.experiments.study"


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


SCALES = {
    "smoke": Scale("smoke", (0,), 3 * 1024, 3, (0.0, 0.5, 1.0), 2, False, rollout_steps=1024,
                   n_envs=4),
    "quick": Scale("quick", (0, 1), 184_320, 20, (0.0, 0.25, 0.5, 0.75, 1.0), 10, False),
    "full": Scale("full", (0, 1, 2, 3, 4), 300_000, 50, (0.0, 0.25, 0.5, 0.75, 1.0), 20, True),
}
DEFAULT_TASK = ("Reach the target beside the compliant obstacle accurately and quickly, "
                "without pressing hard on the obstacle.")


def train_id(method: str, configuration: str, seed: int) -> str:
    return f"train/{method}/{configuration}/seed-{seed}"


def study_jobs(scale: Scale, llm: str = "offline", task: str = DEFAULT_TASK,
               llm_model: str | None = None, llm_base_url: str | None = None) -> list[Job]:
    """Every training, evaluation, heatmap and video job of a study."""
    jobs: list[Job] = []
    runs = [(m, c) for m in ("ppo", "ours") for c in CONFIGURATIONS]
    runs += [(m, HEATMAP_CONFIGURATION) for m in ("lyapunov", "advisor")]
    training = {"steps": scale.steps, "rollout_steps": scale.rollout_steps,
                "n_envs": scale.n_envs, "llm": llm, "task": task, "llm_model": llm_model,
                "llm_base_url": llm_base_url, "eval_episodes": scale.eval_episodes}
    for method, configuration in runs:
        for seed in scale.seeds:
            tid = train_id(method, configuration, seed)
            jobs.append(Job(tid, f"{MODULE}:train_job",
                            {**training, "method": method, "configuration": configuration,
                             "seed": seed}))
            stages = (1, 2, 3) if METHODS[method][1] else (None,)
            for stage in stages:
                suffix = f"/stage-{stage}" if stage else ""
                jobs.append(Job(f"eval/{method}/{configuration}/seed-{seed}{suffix}",
                                f"{MODULE}:eval_job",
                                {"train": tid, "stage": stage, "configuration": configuration,
                                 "episodes": scale.eval_episodes}, after=(tid,)))
    for baseline in ("hand-tuned", "best-fixed"):
        for configuration in CONFIGURATIONS:
            jobs.append(Job(f"eval/{baseline}/{configuration}", f"{MODULE}:eval_job",
                            {"baseline": baseline, "configuration": configuration,
                             "episodes": scale.eval_episodes * len(scale.seeds)}))
    heat_source = train_id("ours", HEATMAP_CONFIGURATION, scale.seeds[0])
    jobs.append(Job("heatmap/held", f"{MODULE}:heatmap_job",
                    {"train": heat_source, "grid": list(scale.heatmap_grid),
                     "episodes": scale.heatmap_episodes}, after=(heat_source,)))
    if scale.retrain_heatmap:
        cells = []
        for alpha in scale.heatmap_grid:
            for beta in scale.heatmap_grid:
                cid = f"train/fixed-ab/{alpha:g}-{beta:g}"
                cells.append(cid)
                jobs.append(Job(cid, f"{MODULE}:train_job",
                                {**training, "method": "lyapunov",
                                 "configuration": HEATMAP_CONFIGURATION, "seed": 0,
                                 "coordination_override": [alpha, beta]}))
        jobs.append(Job("heatmap/retrained", f"{MODULE}:heatmap_job",
                        {"cells": cells, "grid": list(scale.heatmap_grid),
                         "episodes": scale.heatmap_episodes}, after=tuple(cells)))
    for name, spec, configuration in (
        ("hand-tuned-4-6-E", {"baseline": "hand-tuned"}, "4-6-E"),
        ("ours-4-6-E", {"train": train_id("ours", "4-6-E", scale.seeds[0]), "stage": 3}, "4-6-E"),
        ("ours-E", {"train": train_id("ours", "E", scale.seeds[0]), "stage": 3}, "E"),
    ):
        after = (spec["train"],) if "train" in spec else ()
        jobs.append(Job(f"video/{name}", f"{MODULE}:video_job",
                        {**spec, "configuration": configuration}, after=after))
    return jobs


# ----------------------------------------------------------------------------- job functions
def _root_of(folder: Path) -> Path:
    """The study folder of a job folder <root>/jobs/<id...>."""
    parts = folder.parts
    return Path(*parts[: len(parts) - parts[::-1].index("jobs") - 1])


def policy_folder(root: Path, train: str, stage: int | None) -> Path:
    base = job_dir(root, train)
    return base / "refine" / f"stage-{stage or 3}" if (base / "refine").exists() else base / "run"


def train_job(params: dict, folder: Path) -> dict:
    """One training run (ppo, lyapunov) or one 3-stage refinement (advisor, ours)."""
    from avmc.rl.config import build_config
    from avmc.rl.train import train_run

    algo, refined = METHODS[params["method"]]
    env = {"configuration": params["configuration"]}
    if params.get("coordination_override") is not None:
        env["coordination_override"] = tuple(params["coordination_override"])
    config = build_config({"algo": algo, "seed": params["seed"], "total_steps": params["steps"],
                           "rollout_steps": params["rollout_steps"], "n_envs": params["n_envs"],
                           "eval_every": 10**9, "eval_episodes": 2,
                           "checkpoint_every": 10 * params["rollout_steps"], "env": env})
    if not refined:
        status = train_run(folder / "run", config, resume=(folder / "run").exists())
        return {"policy": str(folder / "run"), "steps": status["num_timesteps"]}
    from avmc.experiments.refine import refine
    from avmc.llm.advisors import make_advisor
    from avmc.llm.shaping import gain_limits

    advisor = make_advisor(params["llm"], gain_limits(config.env.gain_box()),
                           model=params.get("llm_model"), base_url=params.get("llm_base_url"))
    results = refine(folder / "refine", config, 3, params["task"], advisor,
                     eval_episodes=params["eval_episodes"], eval_seed=1000 + params["seed"],
                     log=lambda *_: None)
    return {"policy": str(folder / "refine" / "stage-3"),
            "steps": int(sum(r.steps for r in results)),
            "advisor": [{"stage": r.stage, "backend": r.call.backend,
                         "fallback": r.call.fallback, "labels": r.call.parsed().present(),
                         "weights": r.call.guidance["weights"]} for r in results]}


def _policy_factory(root: Path, params: dict):
    """(policy factory taking the env, env config) of a baseline or a trained job's policy."""
    if "baseline" in params:
        from avmc.cli import resolve_controller

        factory, _ = resolve_controller(params["baseline"], params["configuration"])
        return factory, {"configuration": params["configuration"]}
    from avmc.rl.policy import load_policy

    policy, config = load_policy(policy_folder(root, params["train"], params.get("stage")))
    return (lambda env: policy), config["env"]


def eval_job(params: dict, folder: Path) -> dict:
    """Held-out evaluation (metrics.json, traces.npz) and the per-episode values."""
    from avmc.experiments.evaluate import evaluate

    factory, env_config = _policy_factory(_root_of(folder), params)
    result = evaluate(factory, env_config, params["episodes"], EVAL_SEED, policy_needs_env=True)
    result.save(folder)
    keys = ("final_error_m", "reach_time_s", "peak_force_n", "episode_return", "success",
            "oscillation_count")
    return {"summary": result.summary,
            "episodes": {k: [float(getattr(e, k)) for e in result.episodes] for k in keys}}


def heatmap_job(params: dict, folder: Path) -> dict:
    """Return, final error and F_rep over the (alpha, beta) grid."""
    from avmc.experiments.evaluate import evaluate
    from avmc.rl.policy import load_policy

    root, grid = _root_of(folder), params["grid"]
    n = len(grid)
    out = {k: np.full((n, n), np.nan) for k in ("return", "final_error_m", "peak_force_n")}
    for i, alpha in enumerate(grid):
        for j, beta in enumerate(grid):
            if "cells" in params:
                source = policy_folder(root, f"train/fixed-ab/{alpha:g}-{beta:g}", None)
            else:
                source = policy_folder(root, params["train"], 3)
            policy, config = load_policy(source)
            env = {**config["env"], "coordination_override": (alpha, beta)}
            s = evaluate(policy, env, params["episodes"], EVAL_SEED).summary
            for key in out:
                out[key][i, j] = s[key]["mean"]
    return {"grid": grid, **{k: v.tolist() for k, v in out.items()}}


def video_job(params: dict, folder: Path) -> dict:
    from avmc.envs.reach import ReachEnv
    from avmc.experiments.render import render_episode, write_video
    from avmc.robot.scenario import sample_scenarios

    factory, env_config = _policy_factory(_root_of(folder), params)
    env = ReachEnv(**env_config, render_mode="rgb_array")
    scenario = sample_scenarios(1, EVAL_SEED, "eval", env.distribution)[0]
    frames, error = render_episode(env, factory(env), scenario)
    env.close()
    path = write_video(frames, folder / "episode.mp4")
    return {"video": str(path), "final_error_m": error}


def reproduce(out: Path, scale: Scale, llm: str = "offline", executor: str = "local",
              workers: int = 2, ray_address: str | None = None, task: str = DEFAULT_TASK,
              llm_model: str | None = None, llm_base_url: str | None = None, log=print) -> Path:
    """Run (or continue) the whole study into ``out`` and write its REPORT.md."""
    import json
    import time

    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.manifest import manifest
    from avmc.experiments.report import write_report

    if llm == "openai":
        from avmc.llm.advisors import require_api_key

        require_api_key()  # before any job starts
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = study_jobs(scale, llm, task, llm_model, llm_base_url)
    start = time.perf_counter()
    summary = run_jobs(jobs, out, executor, workers, ray_address, log=log)
    wall = time.perf_counter() - start
    (out / "study.json").write_text(json.dumps({
        "scale": scale.__dict__, "llm": llm, "task": task, "executor": executor,
        "jobs": summary, "manifest": manifest(None, wall)}, indent=2, default=list))
    report = write_report(out, scale, summary, wall, llm)
    log(f"{len(summary['done'])} jobs run, {len(summary['skipped'])} skipped, "
        f"{len(summary['failed'])} failed in {wall / 60:.1f} min -> {report}")
    return report
