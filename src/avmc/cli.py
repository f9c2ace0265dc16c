"""The ``avmc`` command line: train, evaluate, tune, render and plot adaptive VMC controllers.

Bad arguments end with one line on stderr that says what is wrong and what is allowed, and exit
status 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from avmc.control.configuration import CONFIGURATIONS, NodeConfiguration

CONTROLLERS = ("hand-tuned", "best-fixed")


class UsageError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line instead of usage + message
        raise UsageError(message)


def _configuration(name: str) -> str:
    try:
        return NodeConfiguration.parse(name).name
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a seed >= 0, got {text!r}")
    return value


def trained_policy_paths(path: Path) -> list[Path]:
    """Run folders (or model files) of a trained controller: one, or one per seed folder."""
    if path.is_dir() and not (path / "model.zip").exists():
        seeds = sorted(p for p in path.glob("seed-*") if (p / "model.zip").exists())
        if not seeds:
            raise UsageError(f"{path} holds no trained policy (model.zip) yet")
        return seeds
    return [path]


def resolve_policies(name: str, configuration: str | None, torque_limit: str | None = None,
                     safety_filter: str | None = None):
    """([(policy factory taking the env, description)], env config) for a controller.

    A trained policy is evaluated in the environment it was trained in (its run's ``env``
    settings: gain ranges and scale, obstacles, ...); ``torque_limit`` and ``safety_filter``
    may override those.
    """
    path = Path(name)
    if name not in CONTROLLERS and (path.is_dir() or path.suffix == ".zip"):
        import torch

        from avmc.rl.policy import load_policy

        # One observation per call: torch's thread pool only adds overhead, and with another
        # process on the cores it made evaluation 20x slower (15.6 s vs 0.84 s, 3 episodes).
        torch.set_num_threads(1)

        found, env_config = [], None
        for item in trained_policy_paths(path):
            try:
                policy, config = load_policy(item)
            except ValueError as err:
                raise UsageError(str(err)) from None
            trained_env = config.get("env", {"configuration": configuration or "4-6-E"})
            trained_on = trained_env.get("configuration", "4-6-E")
            if configuration is not None and trained_on != configuration:
                raise UsageError(f"{item} was trained on {trained_on}, not on {configuration}")
            if env_config is not None and trained_env != env_config:
                raise UsageError(f"the policies under {path} were trained in different "
                                 f"environments; evaluate them one by one")
            env_config = trained_env
            found.append(((lambda env, p=policy: p),
                          {"controller": str(item), "algo": config.get("algo")}))
        if torque_limit is not None:
            env_config = {**env_config, "torque_limit": torque_limit}
        if safety_filter is not None:
            env_config = {**env_config, "safety_filter": safety_filter}
        return found, env_config
    configuration = configuration or "4-6-E"
    factory, described = resolve_controller(name, configuration)
    return [(factory, described)], {"configuration": configuration,
                                    "torque_limit": torque_limit or "paper",
                                    "safety_filter": safety_filter or "none"}


def resolve_controller(name: str, configuration: str):
    """(policy factory taking the env, description) for a fixed-gain controller."""
    from avmc.experiments.baselines import constant_policy, hand_tuned_action, load_fixed_action

    if name == "hand-tuned":
        return (lambda env: constant_policy(hand_tuned_action(env.gain_box))), {"controller": name}
    path = None if name == "best-fixed" else Path(name)
    if path is not None and not path.is_file():
        raise UsageError(f"controller {name!r} is neither one of {', '.join(CONTROLLERS)} "
                         f"nor an existing file or run folder")
    try:
        record = load_fixed_action(path, configuration)
    except (ValueError, json.JSONDecodeError) as err:
        raise UsageError(str(err)) from None
    def factory(env):
        # gains in SI units do not depend on the action scale; "action" alone is taken as is
        if record.get("gains") is not None:
            action = _gains_to_action(env.gain_box, record["gains"], name)
        else:
            action = record["action"]
        action = np.asarray(action, dtype=float)
        if action.shape != env.action_space.shape or not np.all(np.isfinite(action)):
            raise UsageError(f"controller {name!r}: action must be {env.action_space.shape[0]} "
                             f"finite numbers for {configuration}")
        if np.any(np.abs(action) > 1.0):
            raise UsageError(f"controller {name!r}: action values must lie in [-1, 1]")
        return constant_policy(action)

    return factory, {"controller": name, "fixed_gains": record.get("gains")}


def _gains_to_action(box, gains: dict, name: str) -> np.ndarray:
    """An action from {"Kp_E": N/m, "Kd_E": N s/m, "alpha": ..}; errors name what is wrong."""
    names = box.action_names()
    if not isinstance(gains, dict) or set(gains) != set(names):
        raise UsageError(f"controller {name!r}: gains must give exactly {', '.join(names)}")
    try:
        values = np.array([float(gains[n]) for n in names])
        return box.to_action(box.split(values))
    except (TypeError, ValueError) as err:
        raise UsageError(f"controller {name!r}: {err}") from None


def cmd_eval(args: argparse.Namespace) -> int:
    from avmc.experiments.evaluate import evaluate, merge_evaluations
    from avmc.experiments.manifest import manifest

    policies, env_config = resolve_policies(args.controller, args.config, args.torque_limit,
                                            args.safety_filter)
    configuration = env_config["configuration"]
    start = time.perf_counter()
    result = merge_evaluations([
        evaluate(factory, env_config, args.episodes, args.seed, policy_needs_env=True)
        for factory, _ in policies
    ])
    wall = time.perf_counter() - start
    described = {"controllers": [d for _, d in policies], "policies": len(policies)}
    path = result.save(args.out, {**described,
                                  "manifest": manifest(args.seed, wall, episodes=args.episodes)})
    s = result.summary
    print(f"{args.controller} on {configuration}: final error {s['final_error_m']['mean']:.4f} m, "
          f"reach time {s['reach_time_s']['mean']:.3f} s, success {s['success_rate']['mean']:.2f}, "
          f"peak F_rep {s['peak_force_n']['mean']:.1f} N, return {s['return']['mean']:.1f} "
          f"({len(policies)} x {args.episodes} episodes, {wall:.1f} s) -> {path}")
    return 0


def cmd_tune_baseline(args: argparse.Namespace) -> int:
    from avmc.experiments.baselines import tune_fixed_gains
    from avmc.experiments.manifest import manifest

    record = tune_fixed_gains(args.config, args.trials, args.seed, args.episodes_per_trial)
    record["manifest"] = manifest(args.seed, record["wall_time_s"])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "best_fixed.json"
    path.write_text(json.dumps(record, indent=2))
    gains = ", ".join(f"{k}={v:.3g}" for k, v in record["gains"].items())
    print(f"best fixed gains for {args.config}: {gains} (train return "
          f"{record['train_mean_return']:.1f}, {args.trials} trials) -> {path}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from avmc.envs.reach import ReachEnv
    from avmc.experiments.render import render_episode, write_video
    from avmc.robot.scenario import sample_scenarios

    suffix = Path(args.out).suffix
    if suffix not in (".mp4", ".gif", ".png"):
        raise UsageError(f"--out must end in .mp4, .gif or .png, got {args.out!r}")
    policies, env_config = resolve_policies(args.controller, args.config, args.torque_limit,
                                            args.safety_filter)
    factory = policies[0][0]
    env = ReachEnv(**env_config, render_mode="rgb_array")
    policy = factory(env)
    scenario = sample_scenarios(1, args.seed, "eval", env.distribution)[0]
    frames, error = render_episode(env, policy, scenario)
    env.close()
    path = write_video(frames, Path(args.out))
    print(f"rendered {len(frames)} frames ({args.controller}, {env_config['configuration']}, "
          f"seed {args.seed}, "
          f"final error {error:.3f} m) -> {path}")
    return 0


def _seeds(text: str) -> list[int]:
    """"0-4" -> [0, 1, 2, 3, 4]; "0,3,7" -> [0, 3, 7]; "2" -> [2]."""
    try:
        if "-" in text:
            low, high = (int(x) for x in text.split("-", 1))
            seeds = list(range(low, high + 1))
        else:
            seeds = [int(x) for x in text.split(",")]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected seeds like 0-4, 0,2,5 or 3, got {text!r}")
    return seeds


def _train_one(job: tuple[str, dict, bool]) -> dict:
    from avmc.rl.config import TrainConfig
    from avmc.rl.train import train_run

    run_dir, config, resume = job
    return train_run(Path(run_dir), TrainConfig(**config), resume=resume)


def _run_jobs(jobs: list[tuple[str, dict, bool]], n_jobs: int) -> list[dict]:
    if n_jobs <= 1 or len(jobs) == 1:
        return [_train_one(job) for job in jobs]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n_jobs, mp_context=context) as pool:
        return list(pool.map(_train_one, jobs))


def _training_overrides(args: argparse.Namespace) -> dict:
    """Training settings from --config-file, then --algo, --steps and --config on top."""
    from avmc.rl.config import read_overrides

    overrides: dict = {}
    if args.config_file is not None:
        try:
            overrides = read_overrides(Path(args.config_file))
        except ValueError as err:
            raise UsageError(str(err)) from None
    if args.algo is not None:
        overrides["algo"] = args.algo
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    if args.config is not None:
        overrides["env"] = {**overrides.get("env", {}), "configuration": args.config}
    if args.safety_filter is not None:
        overrides["env"] = {**overrides.get("env", {}), "safety_filter": args.safety_filter}
    return overrides


def cmd_train(args: argparse.Namespace) -> int:
    from avmc.rl.config import build_config
    from avmc.rl.train import load_run_config

    if args.resume is not None:
        root = Path(args.resume)
        folders = [root] if (root / "config.json").exists() else sorted(root.glob("seed-*"))
        folders = [f for f in folders if (f / "config.json").exists()]
        if not folders:
            raise UsageError(f"{root} holds no training run to resume")
        jobs = []
        for folder in folders:
            try:
                jobs.append((str(folder), load_run_config(folder).model_dump(mode="json"), True))
            except ValueError as err:
                raise UsageError(str(err)) from None
    else:
        if args.out is None:
            raise UsageError("--out is required (or --resume RUNDIR)")
        overrides = _training_overrides(args)
        jobs = []
        for seed in args.seeds:
            try:
                config = build_config({**overrides, "seed": seed})
            except ValueError as err:
                raise UsageError(str(err)) from None
            jobs.append((str(Path(args.out) / f"seed-{seed}"), config.model_dump(mode="json"),
                         False))
    try:
        statuses = _run_jobs(jobs, args.jobs)
    except ValueError as err:
        raise UsageError(str(err)) from None
    for (folder, _, _), status in zip(jobs, statuses, strict=True):
        print(f"{folder}: {status['state']} at {status['num_timesteps']} steps")
    return 0


def cmd_plot_curves(args: argparse.Namespace) -> int:
    from avmc.experiments.plots import plot_learning_curves

    try:
        path = plot_learning_curves([Path(p) for p in args.runs], Path(args.out))
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(f"learning curves -> {path}")
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    import torch

    from avmc.rl.certificate import check_certificate
    from avmc.rl.lyapunov import LyapunovPPO, task_cost
    from avmc.rl.policy import load_model, load_policy

    torch.set_num_threads(1)
    path = trained_policy_paths(Path(args.controller))[0]
    try:
        model, vec_normalize, config = load_model(path)
        policy, _ = load_policy(path)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if not isinstance(model, LyapunovPPO):
        raise UsageError(f"{path} has no Lyapunov critic (trained with --algo "
                         f"{config.get('algo', 'ppo')}); certify a lyapunov-ppo run")

    def critic(raw):
        obs = vec_normalize.normalize_obs(raw) if vec_normalize is not None else raw
        return model.lyapunov_values(obs)

    env_config = config.get("env", {})
    if args.safety_filter is not None:
        env_config = {**env_config, "safety_filter": args.safety_filter}
    report = check_certificate(
        policy, critic, lambda raw: task_cost(raw, model.n_nodes, model.lyapunov), env_config,
        model.lyapunov.descent_rate, rollout_episodes=args.episodes,
        workspace_states=args.states, seed=args.seed)
    saved = report.save(Path(args.out))
    print(f"{path}: decrease satisfied on {report.decrease_rate_rollouts:.2f} of rollout "
          f"transitions and {report.decrease_rate_workspace:.2f} of {report.n_workspace_states} "
          f"workspace states; {len(report.counterexamples)} counterexamples -> {saved}")
    return 0


def cmd_robustness(args: argparse.Namespace) -> int:
    from avmc.experiments.robustness import (
        Controller,
        markdown_table,
        plot_robustness,
        robustness,
        write_rows,
    )

    controllers = []
    for name in args.controller or ["hand-tuned", "best-fixed"]:
        policies, env_config = resolve_policies(name, args.config)
        if args.config is None:
            args.config = env_config["configuration"]
        label = name
        if Path(name).exists():
            algo = policies[0][1].get("algo") or "policy"
            label = f"{algo} ({Path(name).name})"
        env_config = {k: v for k, v in env_config.items()
                      if k not in ("safety_filter", "disturbances")}
        controllers.append(Controller(label, [f for f, _ in policies], env_config))
    filters = tuple(args.filters.split(","))
    if not set(filters) <= {"none", "tank"} or not filters:
        raise UsageError(f"--filters must list none and/or tank, got {args.filters!r}")
    start = time.perf_counter()
    rows = robustness(controllers, args.episodes, args.seed, filters)
    out = Path(args.out)
    csv_path = write_rows(rows, out)
    (out / "robustness.md").write_text(markdown_table(rows))
    figure = plot_robustness(rows, out / "robustness.png")
    print(f"{len(rows)} rows in {time.perf_counter() - start:.0f} s -> {csv_path}, "
          f"{out / 'robustness.md'}, {figure}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from avmc.experiments.study import SCALES, reproduce

    try:
        reproduce(Path(args.out), SCALES[args.scale], args.llm, args.executor, args.jobs,
                  args.ray_address, args.task, args.llm_model, args.llm_base_url)
    except ValueError as err:
        raise UsageError(str(err)) from None
    return 0


DEFAULT_TASK = ("Reach the target beside the compliant obstacle accurately and quickly, "
                "without pressing hard on the obstacle.")


def _make_advisor(args: argparse.Namespace, env_config):
    from avmc.llm.advisors import make_advisor
    from avmc.llm.shaping import gain_limits

    try:
        return make_advisor(args.llm, gain_limits(env_config.gain_box()), model=args.llm_model,
                            base_url=args.llm_base_url)
    except ValueError as err:
        raise UsageError(str(err)) from None


def cmd_advise(args: argparse.Namespace) -> int:
    from avmc.envs.reach import EnvConfig

    feedback = None
    if args.feedback is not None:
        feedback, env_config = _feedback_of_run(Path(args.feedback), args.episodes, args.seed)
    else:
        env_config = EnvConfig(configuration=args.config or "4-6-E")
    advisor = _make_advisor(args, env_config)
    stage = 1 if feedback is None else feedback.stage + 1
    call = advisor.advise(args.task, feedback, stage)
    if args.json:
        record = call.parsed().model_dump(mode="json")
        if args.explain:
            record = {"guidance": record, "explanation": call.explanation, "notes": call.notes,
                      "backend": call.backend, "fallback": call.fallback,
                      "errors": call.errors}
        print(json.dumps(record, indent=2))
    else:
        guidance = call.parsed()
        print(f"labels: {', '.join(guidance.present()) or 'none'}")
        for label in guidance.present():
            print(f"  {label}: lambda {guidance.weights[label]:.4f}")
        print(f"thresholds: {guidance.thresholds.model_dump()}")
        print(f"rationale: {guidance.rationale}")
        if args.explain:
            print(json.dumps(call.explanation, indent=2))
    return 0


def _feedback_of_run(run: Path, episodes: int, seed: int):
    """(Feedback, EnvConfig) of a finished training run, from a fresh held-out evaluation."""
    from avmc.envs.reach import EnvConfig
    from avmc.experiments.evaluate import evaluate
    from avmc.llm.feedback import Feedback, curve_checkpoints, evaluation_feedback
    from avmc.llm.guidance import Guidance
    from avmc.rl.policy import load_policy

    try:
        policy, config = load_policy(run)
    except ValueError as err:
        raise UsageError(str(err)) from None
    env_config = EnvConfig(**config.get("env", {}))
    guidance = Guidance(**config["guidance"]) if config.get("guidance") else Guidance()
    evaluation = evaluate(policy, env_config.model_dump(), episodes, seed)
    n_nodes = len(env_config.configuration.split("-"))
    stage = int(run.name.split("-")[-1]) if run.name.startswith("stage-") else 1
    feedback = Feedback(stage, curve_checkpoints(run / "curve.csv"),
                        evaluation_feedback(evaluation, guidance, n_nodes), previous=guidance)
    return feedback, env_config


def cmd_refine(args: argparse.Namespace) -> int:
    from avmc.experiments.refine import refine
    from avmc.rl.config import build_config

    overrides = {**_training_overrides(args), "seed": args.seed}
    try:
        config = build_config(overrides)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if not args.task.strip():
        raise UsageError("--task must describe the task")
    advisor = _make_advisor(args, config.env)  # fails here, before training, without a key
    try:
        results = refine(Path(args.out), config, args.stages, args.task, advisor,
                         eval_episodes=args.eval_episodes, eval_seed=args.seed)
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(f"{len(results)} stages -> {Path(args.out) / 'refine.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avmc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p: argparse.ArgumentParser, controller: bool = True) -> None:
        p.add_argument("--config", type=_configuration, default=None if controller else "4-6-E",
                       help=f"node configuration: {', '.join(CONFIGURATIONS)} (default 4-6-E, "
                            f"or the one a trained policy was trained on)")
        p.add_argument("--seed", type=_seed, default=0)
        p.add_argument("--torque-limit", choices=("paper", "franka"), default=None,
                       help="torque limits (default: a trained run's own, else paper)")
        p.add_argument("--safety-filter", choices=("tank", "none"), default=None,
                       help="passivity filter (default: a trained run's own, else none)")
        if controller:
            p.add_argument("--controller", default="hand-tuned",
                           help="hand-tuned, best-fixed, a fixed-gain JSON file, or a training "
                                "run folder / model .zip")

    p = sub.add_parser("eval", help="evaluate a controller on held-out scenarios")
    common(p)
    p.add_argument("--episodes", type=_positive_int, default=30)
    p.add_argument("--out", required=True, help="output folder (metrics.json, traces.npz)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("tune-baseline", help="search the best constant gains (CMA-ES)")
    common(p, controller=False)
    p.add_argument("--trials", type=_positive_int, default=200)
    p.add_argument("--episodes-per-trial", type=_positive_int, default=8)
    p.add_argument("--out", required=True, help="output folder (best_fixed.json)")
    p.set_defaults(func=cmd_tune_baseline)

    p = sub.add_parser("train", help="train PPO or Lyapunov PPO (one run per seed)")
    p.add_argument("--config", type=_configuration, default=None,
                   help=f"node configuration: {', '.join(CONFIGURATIONS)} (default 4-6-E)")
    p.add_argument("--algo", choices=("ppo", "lyapunov-ppo"), default=None)
    p.add_argument("--steps", type=_positive_int, default=None,
                   help="environment steps per run (default 300000)")
    p.add_argument("--seeds", type=_seeds, default=[0], help="e.g. 0-4 (default 0)")
    p.add_argument("--jobs", type=_positive_int, default=1, help="runs in parallel")
    p.add_argument("--config-file", default=None, help="TOML or YAML overrides")
    p.add_argument("--safety-filter", choices=("tank", "none"), default=None,
                   help="passivity filter in the training env (default none)")
    p.add_argument("--out", default=None, help="run folder (one seed-N folder per seed)")
    p.add_argument("--resume", default=None, help="continue the runs in this folder")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("plot", help="figures from run folders")
    plots = p.add_subparsers(dest="figure", required=True, parser_class=_Parser)
    q = plots.add_parser("curves", help="learning curves, mean and 95 %% CI over seeds")
    q.add_argument("runs", nargs="+", help="run folders (each with seed-N folders or one run)")
    q.add_argument("--out", default="curves.png")
    q.set_defaults(func=cmd_plot_curves)

    def llm_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--task", default=DEFAULT_TASK, help="the task in natural language")
        p.add_argument("--llm", choices=("offline", "openai"), default="offline",
                       help="advisor backend (default offline: rules + sentence encoder)")
        p.add_argument("--llm-model", default=None, help="chat model (default gpt-4o)")
        p.add_argument("--llm-base-url", default=None,
                       help="OpenAI-compatible endpoint, e.g. http://localhost:11434/v1")

    p = sub.add_parser("advise", help="print the Guidance the advisor would return")
    llm_options(p)
    p.add_argument("--config", type=_configuration, default=None)
    p.add_argument("--feedback", default=None, help="a finished run (or stage) folder to judge")
    p.add_argument("--episodes", type=_positive_int, default=10,
                   help="held-out episodes evaluated for --feedback")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--json", action="store_true", help="print the Guidance as JSON")
    p.add_argument("--explain", action="store_true",
                   help="also the cue priorities and the rule behind each label")
    p.set_defaults(func=cmd_advise)

    p = sub.add_parser("refine", help="LLM-guided training in stages (Stage 1 -> 2 -> 3)")
    llm_options(p)
    p.add_argument("--config", type=_configuration, default="4-6-E")
    p.add_argument("--algo", choices=("ppo", "lyapunov-ppo"), default="lyapunov-ppo")
    p.add_argument("--stages", type=_positive_int, default=3)
    p.add_argument("--steps", type=_positive_int, default=None,
                   help="environment steps of all stages together (default 300000)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--eval-episodes", type=_positive_int, default=30)
    p.add_argument("--config-file", default=None, help="TOML or YAML training overrides")
    p.add_argument("--safety-filter", choices=("tank", "none"), default=None,
                   help="passivity filter in the training env (default none)")
    p.add_argument("--out", required=True, help="refinement folder")
    p.set_defaults(func=cmd_refine)

    p = sub.add_parser("certify", help="check a Lyapunov PPO run's descent condition")
    p.add_argument("--controller", required=True, help="a lyapunov-ppo run folder or model")
    p.add_argument("--episodes", type=_positive_int, default=10, help="fresh rollouts")
    p.add_argument("--states", type=_positive_int, default=1000, help="workspace states")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--safety-filter", choices=("tank", "none"), default=None)
    p.add_argument("--out", required=True, help="output folder (certificate.json)")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser("robustness", help="metrics against unknown disturbances")
    p.add_argument("--controller", action="append", default=None,
                   help="repeatable: hand-tuned, best-fixed, a gain file or a run folder "
                        "(default: hand-tuned and best-fixed)")
    p.add_argument("--config", type=_configuration, default=None)
    p.add_argument("--episodes", type=_positive_int, default=20)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--filters", default="none,tank", help="none, tank or none,tank")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("reproduce", help="the paper's study end to end, with REPORT.md")
    llm_options(p)
    p.add_argument("--scale", choices=("smoke", "quick", "full"), default="quick")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--jobs", type=_positive_int, default=2, help="jobs in parallel")
    p.add_argument("--ray-address", default=None, help="an existing Ray cluster")
    p.add_argument("--out", required=True, help="study folder")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("render", help="render one held-out episode to MP4/GIF/PNG")
    common(p)
    p.add_argument("--out", required=True, help="FILE.mp4, FILE.gif or FILE.png")
    p.set_defaults(func=cmd_render)
    return parser


def main(argv: list[str] | None = None) -> int:
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: offscreen rendering without X
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except UsageError as err:
        print(f"avmc: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("avmc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
