"""Commands that train: train (one run per seed), refine (LLM-guided stages), plot."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from avmc.cli.options import (
    UsageError,
    env_choice,
    env_options,
    episodes,
    inference_threads,
    jobs,
    llm_options,
    make_advisor,
    out_dir,
    run_options,
    seeds,
    stages,
    training_options,
    trials,
)
from avmc.control.configuration import DEFAULT_CONFIGURATION
from avmc.errors import InputError, require_extras
from avmc.experiments.start import (
    CONDITIONED_LEARNING_RATE,
    CONDITIONED_STEPS,
    REFINE_FROM_CONDITIONED_STEPS,
)

__all__ = ["add_commands"]

REFINE_ALGO = "lyapunov-ppo"  # refine's learner: the paper's method


def training_overrides(args: argparse.Namespace) -> tuple[dict, str | None]:
    """(settings, the file they came from): --config-file, then the flags on top."""
    from avmc.rl.config import read_overrides

    overrides: dict = {}
    if args.config_file is not None:
        overrides = read_overrides(Path(args.config_file))
    if args.algo is not None:
        overrides["algo"] = args.algo
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    env = {**overrides.get("env", {}), **env_choice(args).overrides()}
    if args.nodes is not None:
        env["configuration"] = args.nodes
    if env:
        overrides["env"] = env
    pool = {k: v for k, v in (("start_trials", getattr(args, "pool_trials", None)),
                              ("start_episodes", getattr(args, "pool_episodes", None)))
            if v is not None}
    if pool and not getattr(args, "conditioned", False):
        raise UsageError("--pool-trials and --pool-episodes are a conditioned run's "
                         "(add --conditioned)")
    if getattr(args, "conditioned", False) and getattr(args, "resume", None) is None:
        overrides["conditioning"] = {**overrides.get("conditioning", {}), **pool}
        overrides.setdefault("total_steps", CONDITIONED_STEPS)
        overrides.setdefault("learning_rate", CONDITIONED_LEARNING_RATE)
    return overrides, args.config_file


def cmd_train(args: argparse.Namespace) -> int:
    from avmc.experiments.jobs import StudyInterrupted, read_result, run_jobs
    from avmc.experiments.runs import TrainRunJob
    from avmc.rl.config import build_config
    from avmc.rl.run import seed_folder
    from avmc.rl.train import plan_run, resume_configs

    require_extras("rl")
    overrides, source = training_overrides(args)
    if args.resume is not None:
        root = Path(args.resume)
        folders, configs = resume_configs(root, overrides, source)
    else:
        if args.out is None:
            raise UsageError("--out is required (or --resume RUNDIR)")
        chosen = seeds(args.seeds or ["0"])
        configs = [build_config({**overrides, "seed": s}, source) for s in chosen]
        _refuse_a_run_inside_a_run(Path(args.out))
        root = out_dir(args.out, "run folder")
        folders = [seed_folder(root, s) for s in chosen]
    resume = args.resume is not None
    _say_the_budget(overrides.get("total_steps"), [configs[0].total_steps],
                    configs[0].rollout_steps)
    for folder, config in zip(folders, configs, strict=True):
        print(f"{folder}: {plan_run(folder, config, resume, overrides.get('total_steps'))}")
        _say_an_empty_curve(folder, config, config.total_steps)
    if args.jobs > 1:
        inference_threads()
    start = None
    if configs[0].conditioning is not None:  # one pool of shaped optima for every seed
        from avmc.experiments.conditioned import ensure_pool

        start = str(ensure_pool(root if args.resume is None else folders[0].parent, configs[0],
                                log=lambda line: print(line, flush=True)))
    jobs = [TrainRunJob(str(folder), config.model_dump(mode="json"), resume, start)
            for folder, config in zip(folders, configs, strict=True)]
    try:
        summary = run_jobs(jobs, root, "local" if args.jobs > 1 else "inline", args.jobs,
                           log=lambda *_: None, skip_finished=False)
    except StudyInterrupted as err:  # the runs keep their checkpoints
        from avmc.rl.train import mark_interrupted

        for folder in folders:  # a worker stopped from outside could not say so itself
            mark_interrupted(folder)
        raise KeyboardInterrupt(f"{err}".replace("rerun the same command to resume",
                                                 f"continue with: avmc train --resume {root}")
                                ) from None
    for job in jobs:
        result = read_result(root, job) if job.id in summary.done else None
        if result is not None:
            print(f"{job.run_dir}: {result.state} at {result.num_timesteps} steps")
        else:
            print(f"{job.run_dir}: failed: {_job_error(job)}", file=sys.stderr)
    return 0 if len(summary.done) == len(jobs) else 1


def _refuse_a_run_inside_a_run(out: Path) -> None:
    """``--out`` names the folder that holds the seed-N runs: not a run folder itself, nor a
    folder inside one (``train --out RUN/seed-0`` would nest RUN/seed-0/seed-0)."""
    for folder in (out, *out.resolve().parents):
        if (folder / "config.json").exists():
            raise UsageError(f"--out {out} is {'' if folder == out else 'inside '}the training "
                             f"run {folder}; train into a new folder, or continue that run with "
                             f"--resume {folder}")


def _job_error(job) -> str:
    from avmc.evaluation.records import read_json

    path = job.folder(Path(".")) / "error.json"
    return read_json(path, "job error")["error"] if path.exists() else "did not finish"


def _say_the_budget(asked: int | None, trained: list[int], rollout_steps: int) -> None:
    """One line before training where the steps asked for are not what is trained: PPO
    learns from whole rollouts (rl/config.py, ``whole_rollouts``; the same rule everywhere)."""
    if asked is None or asked == sum(trained):
        return
    stages = (f" ({len(trained)} stages: {' + '.join(map(str, trained))})"
              if len(trained) > 1 else "")
    print(f"note: a budget of {asked} steps trains {sum(trained)}{stages}: PPO learns from "
          f"whole rollouts of {rollout_steps} steps", file=sys.stderr)


def cmd_refine(args: argparse.Namespace) -> int:
    from avmc.experiments.refine import StageStart, refine, stage_budgets
    from avmc.experiments.start import START_MODES
    from avmc.rl.config import build_config

    require_extras("rl", "llm", *(("tune",) if args.start == "shaped-optimum" else ()))
    overrides, source = training_overrides(args)
    if args.start in START_MODES:
        overrides.setdefault("algo", REFINE_ALGO)
        overrides.setdefault("env", {}).setdefault("configuration", DEFAULT_CONFIGURATION)
        config = build_config({**overrides, "seed": args.seed}, source)
        start = StageStart(args.start, args.start_trials, args.start_episodes)
    else:
        config, start = conditioned_start(args, overrides)
    if not args.task.strip():
        raise UsageError("--task must describe the task")
    advisor = make_advisor(args, config.env)  # fails here, before any work, without a key
    budgets = stage_budgets(config.total_steps, args.stages, config.rollout_steps)
    _say_the_budget(overrides.get("total_steps"), budgets, config.rollout_steps)
    _say_an_empty_curve(Path(args.out) / "stage-1", config, budgets[0])
    existed = Path(args.out).exists()
    out = out_dir(args.out, "refinement folder")
    try:
        results = refine(out, config, args.stages, args.task, advisor,
                         eval_episodes=args.eval_episodes, eval_seed=args.seed, start=start)
    except InputError:
        if not existed and not any(out.iterdir()):  # a refused refine leaves no folder
            out.rmdir()
        raise
    print(f"{len(results)} stages -> {out / 'refine.json'}")
    return 0


def _say_an_empty_curve(folder: Path, config, steps: int) -> None:
    """A note on stderr where ``steps`` over the config's envs end before any episode does
    (curve.csv would be empty and `plot curves` refuse it later)."""
    episode = -(-config.env.episode_steps // config.env.control_every)  # env steps
    if 0 < steps // config.n_envs < episode:
        print(f"{folder}: note: {steps} steps over {config.n_envs} envs end before any "
              f"episode does ({episode} steps each): curve.csv will be empty", file=sys.stderr)


def conditioned_start(args: argparse.Namespace, overrides: dict):
    """(training config, StageStart) of ``refine --start RUN``: the conditioned run's own
    config (its env, learner and learning rate) for one text, ``--steps`` and ``--seed`` on
    top; the run's seed-N folder (N = ``--seed``) where RUN holds several."""
    from avmc.experiments.start import StageStart
    from avmc.rl.config import TrainConfig
    from avmc.rl.run import TrainedRun, seed_folder

    path = Path(args.start)
    if not path.exists():
        raise UsageError(f"--start {args.start}: neither shaped-optimum, config nor a run folder")
    if (seed_folder(path, args.seed) / "config.json").exists():
        path = seed_folder(path, args.seed)
    run = TrainedRun.open(path)
    if not run.recorded or run.record.get("conditioning") is None:
        raise UsageError(f"--start {path} is not a conditioned run (avmc train --conditioned): "
                         f"start at shaped-optimum or config instead")
    asked = {k: v for k, v in overrides.items() if k not in ("total_steps", "conditioning",
                                                            "learning_rate")}
    for key, value in asked.items():
        own = run.record.get(key)
        if key == "env":
            own = {k: run.record["env"].get(k) for k in value}
        if value != own:
            raise UsageError(f"--start {path} was trained with {key} {own}, not {value}: a "
                             f"refinement from it keeps its settings (leave the option out)")
    record = {k: v for k, v in run.record.items() if k in TrainConfig.model_fields}
    record.update(conditioning=None, seed=args.seed,
                  total_steps=overrides.get("total_steps", REFINE_FROM_CONDITIONED_STEPS))
    return TrainConfig(**record), StageStart("conditioned", policy=str(path))


def cmd_plot_curves(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.plots import plot_learning_curves

    require_extras("plot")
    out = prepare_output_file(Path(args.out), (".png", ".pdf", ".svg"), "--out")
    path = plot_learning_curves([Path(p) for p in args.runs], out, labels=args.label)
    print(f"learning curves -> {path}")
    return 0


def cmd_plot_actions(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.plots import plot_actions

    require_extras("plot")
    out = prepare_output_file(Path(args.out), (".png", ".pdf", ".svg"), "--out")
    figure = plot_actions([Path(p) for p in args.runs], out, labels=args.label)
    print(f"actions over training -> {figure}")
    return 0


def add_commands(sub, parser_class) -> None:
    """train, refine, plot curves / actions."""
    from avmc.experiments.start import START_MODES, StageStart

    p = sub.add_parser("train", help="train PPO or Lyapunov PPO (one run per seed)")
    env_options(p)
    training_options(p, algo_default=None)
    p.add_argument("--seeds", nargs="+", action="extend", default=None,
                   help="e.g. 0-4 or 0 2 5 (default 0)")
    p.add_argument("--jobs", type=jobs, default=1, help="runs in parallel")
    p.add_argument("--out", default=None, help="run folder (one seed-N folder per seed)")
    p.add_argument("--resume", default=None,
                   help="continue the runs in this folder (--steps may extend them)")
    p.add_argument("--pool-trials", type=trials, default=None,
                   help="with --conditioned: CMA-ES trials per anchor of the start's pool "
                        "(default 30)")
    p.add_argument("--pool-episodes", type=episodes, default=None,
                   help="with --conditioned: training scenarios per trial (default 24)")
    p.add_argument("--conditioned", action="store_true",
                   help="one policy for every task: it reads the Guidance, drawn per episode "
                        "(default: the distilled start alone, --steps 0; --steps N fine-tunes "
                        f"it with PPO at learning rate {CONDITIONED_LEARNING_RATE:g}; "
                        "docs/conditioned.md)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("refine", help="LLM-guided training in stages (Stage 1 -> 2 -> 3)")
    llm_options(p)
    env_options(p)  # --nodes: DEFAULT_CONFIGURATION, or a conditioned --start's own
    training_options(p, algo_default=None, fallback=REFINE_ALGO)
    p.add_argument("--stages", type=stages, default=3, help="refinement stages")
    p.add_argument("--eval-episodes", type=episodes, default=30,
                   help="held-out episodes evaluated after each stage")
    p.add_argument("--start", default=StageStart.mode,
                   help=f"where Stage 1's policy starts: {START_MODES[0]}, the best constant "
                        f"gains under its shaped reward (default); {START_MODES[1]}, the "
                        "training config's initial_action; or a conditioned run's folder "
                        "(avmc train --conditioned), its policy held at each stage's Guidance "
                        "and fine-tuned with the run's own settings (default --steps "
                        f"{REFINE_FROM_CONDITIONED_STEPS})")
    p.add_argument("--start-trials", type=trials, default=StageStart.trials,
                   help="CMA-ES trials of the shaped-optimum search")
    p.add_argument("--start-episodes", type=episodes, default=StageStart.episodes,
                   help="training scenarios per trial of the shaped-optimum search")
    run_options(p, "refinement folder")
    p.set_defaults(func=cmd_refine)

    p = sub.add_parser("plot", help="figures from run folders")
    plots = p.add_subparsers(dest="figure", required=True, parser_class=parser_class)
    q = plots.add_parser("curves", help="learning curves, mean and 95 %% CI over seeds")
    q.add_argument("runs", nargs="+", help="run folders (each with seed-N folders or one run)")
    q.add_argument("--out", default="curves.png", help="figure file (.png, .pdf, .svg)")
    q.add_argument("--label", nargs="+", default=None,
                   help="one label per run folder (default: the folder, its algorithm and "
                        "nodes); each folder is one line, its seeds pooled")
    q.set_defaults(func=cmd_plot_curves)
    q = plots.add_parser("actions", help="the gains, alpha, beta and std the policy chose over "
                                         "training (updates.csv)")
    q.add_argument("runs", nargs="+", help="run folders (each with seed-N folders or one run)")
    q.add_argument("--out", default="actions.png", help="figure file (.png, .pdf, .svg)")
    q.add_argument("--label", nargs="+", default=None,
                   help="one label per run folder (default: the folder, its algorithm and "
                        "nodes)")
    q.set_defaults(func=cmd_plot_actions)
