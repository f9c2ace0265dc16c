"""The ``avmc`` command line: train, evaluate, tune, render, refine and study adaptive VMC.

A thin parser over library calls. Conventions, the same in every subcommand:

* ``--nodes`` is the node configuration (E, 6-E, 4-6-E; ``--config`` is an alias), a file of
  settings is ``--config-file``;
* a list option takes one or more values, space- or comma-separated, and may be repeated
  (``--seeds 0-4``, ``--seeds 0 2 5``, ``--controller hand-tuned runs/ppo``); integer lists
  accept ranges;
* outputs (``--out``) are checked before any work starts;
* a problem with the input ends with one line on stderr that says what is wrong and what is
  allowed, exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
import time
from pathlib import Path

from pydantic import ValidationError

from avmc.control.configuration import CONFIGURATIONS, NodeConfiguration
from avmc.control.references import NODE_REFERENCES
from avmc.envs.families import FAMILY_SETTINGS, family_settings
from avmc.envs.readings import DEFAULT_READING, READINGS, reading_settings
from avmc.errors import InputError, validation_message

# what an OSError may say that is the machine's, not a bug: one line, exit 1
MACHINE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EPERM)


class UsageError(Exception):
    """A problem with the command line itself: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line instead of usage + message
        raise UsageError(message)


# ----------------------------------------------------------------------------- value types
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


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a seed >= 0, got {text!r}")
    return value


def _items(values: list[str] | None) -> list[str]:
    """The items of a list option: every value split at commas, empty ones dropped."""
    return [item for value in values or () for item in value.split(",") if item]


def _seeds(values: list[str]) -> list[int]:
    """"0-4" -> [0, 1, 2, 3, 4]; "0,3,7" or "0 3 7" -> [0, 3, 7]; each seed once."""
    seeds: list[int] = []
    for item in _items(values):
        try:
            if "-" in item:
                low, high = (int(x) for x in item.split("-", 1))
                seeds += list(range(low, high + 1))
            else:
                seeds.append(int(item))
        except ValueError:
            raise UsageError(f"--seeds: expected seeds like 0-4, 0,2,5 or 3, got {item!r}") \
                from None
    if not seeds or min(seeds) < 0:
        raise UsageError(f"--seeds: expected seeds >= 0, got {' '.join(values)!r}")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise UsageError(f"--seeds: seed {repeated[0]} is given twice; each seed trains one "
                         f"run folder")
    return seeds


# ----------------------------------------------------------------------------- option groups
def env_options(p: argparse.ArgumentParser, nodes_default: str | None = None) -> None:
    """The environment: node configuration, readings, torque limit, passivity filter."""
    p.add_argument("--nodes", "--config", dest="nodes", type=_configuration,
                   default=nodes_default,
                   help=f"node configuration: {', '.join(CONFIGURATIONS)} (default "
                        f"{nodes_default or '4-6-E, or the one a trained policy was trained on'})")
    p.add_argument("--reading", choices=tuple(READINGS), default=None,
                   help=f"the reading of the paper's text (docs/design-choices.md; default: a "
                        f"trained run's own, else {DEFAULT_READING}): where links 4 and 6 are "
                        f"pulled and which torque eq. 9 charges")
    p.add_argument("--node-reference", choices=NODE_REFERENCES, default=None,
                   help="where links 4 and 6 are pulled (overrides the reading's)")
    p.add_argument("--torque-term", choices=("total", "task"), default=None,
                   help="the torque eq. 9 charges: total (with gravity) or task (overrides "
                        "the reading's)")
    p.add_argument("--torque-limit", choices=("paper", "franka"), default=None,
                   help="torque limits (default: a trained run's own, else paper)")
    p.add_argument("--safety-filter", choices=("tank", "none"), default=None,
                   help="passivity filter (default: a trained run's own, else none)")
    p.add_argument("--lambda-torque", type=_non_negative_float, default=None,
                   help="eq. 9's torque weight (default: a trained run's own, else 1e-4)")
    p.add_argument("--lambda-force", type=_non_negative_float, default=None,
                   help="eq. 9's force weight (default: a trained run's own, else 1e-4)")
    p.add_argument("--family", choices=tuple(FAMILY_SETTINGS), default=None,
                   help="task family (docs/training.md; default: a trained run's own, else "
                        "paper): fragile draws each obstacle's cost of being pressed")


def env_overrides(args: argparse.Namespace, reading: bool = True) -> dict:
    """The env settings given on the command line: the family's, the reading's, then the single
    flags."""
    family = family_settings(args.family) if getattr(args, "family", None) else {}
    explicit = {k: v for k, v in (("node_reference", args.node_reference),
                                  ("torque_term", args.torque_term),
                                  ("torque_limit", args.torque_limit),
                                  ("safety_filter", args.safety_filter),
                                  ("lambda_torque", getattr(args, "lambda_torque", None)),
                                  ("lambda_force", getattr(args, "lambda_force", None)))
                if v is not None}
    if reading and args.reading is not None:
        return {**family, **reading_settings(args.reading), **explicit}
    return {**family, **explicit}


def llm_options(p: argparse.ArgumentParser) -> None:
    from avmc.experiments.study import DEFAULT_TASK

    p.add_argument("--task", default=DEFAULT_TASK, help="the task in natural language")
    p.add_argument("--llm", choices=("offline", "openai"), default="offline",
                   help="advisor backend (default offline: rules + sentence encoder)")
    p.add_argument("--llm-model", default=None, help="chat model (default gpt-4o)")
    p.add_argument("--llm-base-url", default=None,
                   help="OpenAI-compatible endpoint, e.g. http://localhost:11434/v1")
    p.add_argument("--llm-protocol", choices=("guidance", "classify"), default="guidance",
                   help="what the model writes: the whole Guidance, or only the task's "
                        "priority and the labels (the offline rules do the rest; for small "
                        "local models)")
    p.add_argument("--priority", default=None,
                   help="override the offline reading of the task: safety, compliance, "
                        "efficiency, or weights like safety=0.6,efficiency=0.4")


def training_options(p: argparse.ArgumentParser, algo_default: str | None) -> None:
    p.add_argument("--algo", choices=("ppo", "lyapunov-ppo"), default=algo_default)
    p.add_argument("--steps", type=_positive_int, default=None,
                   help="environment steps per run (default 300000)")
    p.add_argument("--config-file", default=None, help="TOML or YAML training overrides")


def _out_dir(path: str, what: str = "output folder") -> Path:
    from avmc.evaluation.records import prepare_output_dir

    return prepare_output_dir(Path(path), what)


def _inference_threads() -> None:
    """One torch thread for batch-1 inference: with another process on the cores the thread
    pool made evaluation 20x slower (15.6 s vs 0.84 s, 3 episodes)."""
    from avmc.rl.policy import set_torch_threads

    set_torch_threads(1)


def _controller(name: str, args: argparse.Namespace):
    from avmc.experiments.controllers import is_trained, resolve_controller

    if is_trained(name):
        _inference_threads()
    return resolve_controller(name, args.nodes, env_overrides(args))


# ----------------------------------------------------------------------------- commands
def cmd_eval(args: argparse.Namespace) -> int:
    from avmc.evaluation.evaluate import evaluate, merge_evaluations
    from avmc.evaluation.manifest import manifest

    controller = _controller(args.controller, args)
    out = _out_dir(args.out)
    start = time.perf_counter()
    result = merge_evaluations([
        evaluate(factory, controller.env_config, args.episodes, args.seed, policy_needs_env=True)
        for factory in controller.factories
    ])
    wall = time.perf_counter() - start
    described = {"controllers": controller.described, "policies": len(controller.factories)}
    path = result.save(out, {**described,
                             "manifest": manifest(args.seed, wall, episodes=args.episodes)})
    s = result.summary
    print(f"{args.controller} on {controller.env_config['configuration']}: final error "
          f"{s.final_error_m.mean:.4f} m, reach time {s.reach_time_s.mean:.3f} s, success "
          f"{s.success_rate.mean:.2f}, peak F_rep {s.peak_force_n.mean:.1f} N, return "
          f"{s.episode_return.mean:.1f} ({len(controller.factories)} x {args.episodes} "
          f"episodes, {wall:.1f} s) -> {path}")
    return 0


def cmd_tune_baseline(args: argparse.Namespace) -> int:
    from avmc.envs.reach import EnvConfig
    from avmc.evaluation.manifest import manifest
    from avmc.evaluation.records import write_json
    from avmc.experiments.tuning import tune_fixed_gains

    env = EnvConfig(**env_overrides(args), configuration=args.nodes)
    out = _out_dir(args.out)
    record = tune_fixed_gains(env.configuration, args.trials, args.seed,
                              args.episodes_per_trial, env.model_dump(mode="json"))
    record["manifest"] = manifest(args.seed, record["wall_time_s"])
    path = write_json(out / "best_fixed.json", record)
    gains = ", ".join(f"{k}={v:.3g}" for k, v in record["gains"].items())
    print(f"best fixed gains for {env.configuration}: {gains} (train return "
          f"{record['train_mean_return']:.1f}, {args.trials} trials) -> {path}")
    return 0


def cmd_shaped_optimum(args: argparse.Namespace) -> int:
    from avmc.envs.reach import EnvConfig
    from avmc.evaluation.records import write_json
    from avmc.evaluation.stats import Summary
    from avmc.experiments.optimum import diagnose_guidance

    env = EnvConfig(**env_overrides(args), configuration=args.nodes)
    if not args.task.strip():
        raise UsageError("--task must describe the task")
    call = _make_advisor(args, env).advise(args.task, None, 1)
    out = _out_dir(args.out)
    record = diagnose_guidance(call.parsed(), env, args.trials, args.episodes_per_trial,
                               args.episodes, search_seed=args.seed + 1, eval_seed=args.seed)
    record["task"] = args.task
    path = write_json(out / "optimum.json", record)
    print(f"{env.configuration}, {args.episodes} held-out episodes; R^LLM under Stage 1's "
          f"Guidance of the task")
    print("controller       Kp_E (N/m)  Kd_E (N s/m)  peak F_rep (N)  reach (s)  final error (m)"
          "  success  eq. 9 return  shaped return")
    for name, c in record["controllers"].items():
        mean = {k: Summary.of([float("nan") if v is None else v for v in values]).mean
                for k, values in c["episodes"].items()}
        print(f"{name:<16} {c['gains']['Kp_E']:>10.0f}  {c['gains']['Kd_E']:>12.1f}  "
              f"{mean['peak_force_n']:>14.1f}  {mean['reach_time_s']:>9.3f}  "
              f"{mean['final_error_m']:>15.4f}  {mean['success']:>7.2f}  "
              f"{mean['episode_return']:>12.2f}  "
              f"{Summary.of(c['shaped_return']).text(digits=2)}")
    print(f"-> {path}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from avmc.envs.reach import ReachEnv
    from avmc.evaluation.records import prepare_output_file
    from avmc.evaluation.video import VIDEO_SUFFIXES, render_episode, write_video
    from avmc.robot.scenario import sample_scenarios

    out = prepare_output_file(Path(args.out), VIDEO_SUFFIXES, "--out")
    controller = _controller(args.controller, args)
    env = ReachEnv(**controller.env_config, render_mode="rgb_array")
    policy = controller.factories[0](env)
    scenario = sample_scenarios(1, args.seed, "eval", env.distribution)[0]
    frames, error = render_episode(env, policy, scenario)
    env.close()
    path = write_video(frames, out)
    print(f"rendered {len(frames)} frames ({args.controller}, "
          f"{controller.env_config['configuration']}, seed {args.seed}, "
          f"final error {error:.3f} m) -> {path}")
    return 0


def _training_overrides(args: argparse.Namespace) -> tuple[dict, str | None]:
    """(settings, the file they came from): --config-file, then the flags on top."""
    from avmc.rl.config import read_overrides

    overrides: dict = {}
    if args.config_file is not None:
        overrides = read_overrides(Path(args.config_file))
    if args.algo is not None:
        overrides["algo"] = args.algo
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    env = {**overrides.get("env", {}), **env_overrides(args)}
    if args.nodes is not None:
        env["configuration"] = args.nodes
    if env:
        overrides["env"] = env
    return overrides, args.config_file


def cmd_train(args: argparse.Namespace) -> int:
    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.runs import TrainRunJob
    from avmc.rl.config import build_config
    from avmc.rl.train import load_run_config, plan_run

    overrides, source = _training_overrides(args)
    if args.resume is not None:
        root = Path(args.resume)
        folders = [root] if (root / "config.json").exists() else sorted(root.glob("seed-*"))
        folders = [f for f in folders if (f / "config.json").exists()]
        if not folders:
            raise InputError(f"{root} holds no training run to resume")
        configs = []
        for folder in folders:
            stored = load_run_config(folder).model_dump(mode="json")
            # flags given with --resume change the stored settings; plan_run says if allowed
            merged = {**stored, **{k: v for k, v in overrides.items() if k != "env"}}
            merged["env"] = {**stored["env"], **overrides.get("env", {})}
            configs.append(build_config(merged, source))
        resume = True
    else:
        if args.out is None:
            raise UsageError("--out is required (or --resume RUNDIR)")
        seeds = _seeds(args.seeds or ["0"])
        configs = [build_config({**overrides, "seed": seed}, source) for seed in seeds]
        root = _out_dir(args.out, "run folder")
        folders = [root / f"seed-{seed}" for seed in seeds]
        resume = False
    for folder, config in zip(folders, configs, strict=True):
        action = plan_run(folder, config, resume)  # refuses before any run starts
        print(f"{folder}: {action}")
    if args.jobs > 1:
        _inference_threads()
    jobs = [TrainRunJob(str(folder), config.model_dump(mode="json"), resume)
            for folder, config in zip(folders, configs, strict=True)]
    summary = run_jobs(jobs, root, "local" if args.jobs > 1 else "inline", args.jobs,
                       log=lambda *_: None, skip_finished=False)
    from avmc.experiments.jobs import read_result

    for job in jobs:
        result = read_result(root, job) if job.id in summary.done else None
        if result is not None:
            print(f"{job.run_dir}: {result.state} at {result.num_timesteps} steps")
        else:
            error = _job_error(job)
            print(f"{job.run_dir}: failed: {error}", file=sys.stderr)
    return 0 if len(summary.done) == len(jobs) else 1


def _job_error(job) -> str:
    from avmc.evaluation.records import read_json

    path = job.folder(Path(".")) / "error.json"
    return read_json(path, "job error")["error"] if path.exists() else "did not finish"


def cmd_plot_curves(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.plots import plot_learning_curves

    out = prepare_output_file(Path(args.out), (".png", ".pdf", ".svg"), "--out")
    path = plot_learning_curves([Path(p) for p in args.runs], out)
    print(f"learning curves -> {path}")
    return 0


def cmd_plot_actions(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.plots import plot_actions

    out = prepare_output_file(Path(args.out), (".png", ".pdf", ".svg"), "--out")
    print(f"actions over training -> {plot_actions([Path(p) for p in args.runs], out)}")
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    from avmc.rl.certificate import certify_run

    _inference_threads()
    out = _out_dir(args.out)
    report, saved, path = certify_run(Path(args.controller), out, args.episodes, args.states,
                                      args.seed, env_overrides(args))
    for name, c in report.candidates.items():
        print(f"{path} [{name}: {c.condition}]: holds on {c.rollout_rate:.3f} of the rollout "
              f"transitions and {c.workspace_rate:.3f} of the workspace states in the region "
              f"({report.rollout_region_share:.2f} and {report.workspace_region_share:.2f} of "
              f"them); {len(c.counterexamples)} counterexamples")
        if c.rollout_rate_along == c.rollout_rate_along:  # energy candidates
            print(f"  along the rollouts, gain changes charged: {c.rollout_rate_along:.3f}")
    from avmc.experiments.plots import plot_certificate

    print(f"-> {saved}, {plot_certificate(report, out / 'certificate.png')}")
    return 0


def cmd_robustness(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import write_text
    from avmc.experiments.robustness import markdown_table, plot_robustness, robustness, write_rows

    filters = tuple(_items(args.filters))
    if not filters or not set(filters) <= {"none", "tank"}:
        raise UsageError(f"--filters must list none and/or tank, got {' '.join(args.filters)!r}")
    out = _out_dir(args.out)
    controllers = []
    for name in _items(args.controller) or ["hand-tuned", "best-fixed"]:
        controller = _controller(name, args)
        args.nodes = args.nodes or controller.env_config["configuration"]
        controllers.append(controller)
    start = time.perf_counter()
    rows = robustness(controllers, args.episodes, args.seed, filters)
    csv_path = write_rows(rows, out)
    write_text(out / "robustness.md", markdown_table(rows))
    figure = plot_robustness(rows, out / "robustness.png")
    print(f"{len(rows)} rows in {time.perf_counter() - start:.0f} s -> {csv_path}, "
          f"{out / 'robustness.md'}, {figure}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from avmc.experiments.study import SCALES, Study, StudySettings, reproduce

    settings = StudySettings(args.llm, args.task, args.llm_model, args.llm_base_url,
                             args.reading or DEFAULT_READING, env_overrides(args, reading=False))
    reproduce(Path(args.out), Study(SCALES[args.scale], settings), args.executor, args.jobs,
              args.ray_address)
    return 0


def cmd_schedule(args: argparse.Namespace) -> int:
    from avmc.envs.reach import EnvConfig
    from avmc.evaluation.records import write_json
    from avmc.experiments.schedules import LAWS, headroom

    laws = _items(args.law)
    unknown = [law for law in laws if law not in LAWS]
    if unknown:
        raise UsageError(f"--law: unknown gain law {unknown[0]!r}; allowed: {', '.join(LAWS)}")
    env = EnvConfig(**env_overrides(args), configuration=args.nodes)
    out = _out_dir(args.out)
    rows = headroom(env.configuration, laws, args.trials, args.episodes, args.seed,
                    env.model_dump(mode="json"), episodes_per_trial=args.episodes_per_trial)
    path = write_json(out / "headroom.json", rows)
    print(f"{len(rows)} gain laws -> {path}")
    return 0


def cmd_train_reader(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file, write_json
    from avmc.llm.corpus import HANDWRITTEN, TEST, load
    from avmc.llm.reader import TaskReader, reader_scores, save_weights, train_reader

    if args.cross_validate:
        from avmc.llm.reader import cross_validate_reader

        print("weight  text_l2  " + "  ".join(f"{t:>14}" for t, _ in HANDWRITTEN)
              + "            mean  (texts / pairs)")
        for row in cross_validate_reader(seed=args.seed, texts=args.texts):
            cells = "  ".join(f"{a:>8.3f} / {p:.2f}" for a, p in row["held_out"].values())
            print(f"{row['handwritten_weight']:>6}  {row['text_l2']:>7g}  {cells}  "
                  f"{row['mean'][0]:>8.3f} / {row['mean'][1]:.2f}")
        return 0
    out = prepare_output_file(Path(args.out), (".npz",), "--out")
    weights, record = train_reader(args.seed, args.texts,
                                   handwritten_weight=args.handwritten_weight)
    reader = TaskReader(weights)
    for texts, pairs in HANDWRITTEN:  # trained on: a check of the fit, not a score
        record[f"train_{texts}"] = reader_scores(reader, load(texts), load(pairs))
    record["test"] = reader_scores(reader, load(TEST[0]), load(TEST[1]))
    save_weights(weights, out)
    report = write_json(out.with_suffix(".json"), record)
    for split in [f"train_{texts}" for texts, _ in HANDWRITTEN] + ["test"]:
        s = record[split]
        print(f"{split}: largest lambda on the label for {s['largest_lambda_on_label']:.3f} of "
              f"{s['n']} texts; safety ratio higher in {s['pairs_safety_ratio_higher']:.2f} of "
              f"{s['pairs_n']} pairs")
    print(f"-> {out}, {report}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import write_json, write_text
    from avmc.experiments.sweeps import fixed_gain_sweep, sweep_table

    names = list(READINGS) if "all" in _items(args.reading) else _items(args.reading)
    unknown = [n for n in names if n not in READINGS]
    if unknown or not names:
        raise UsageError(f"--reading: unknown reading {unknown[0] if unknown else ''!r}; "
                         f"allowed: all, {', '.join(READINGS)}")
    out = _out_dir(args.out)
    start = time.perf_counter()
    sweeps = {}
    for name in names:
        sweeps[name] = fixed_gain_sweep(name, args.episodes)
        write_json(out / f"sweep-{name}.json", sweeps[name].model_dump())
    path = write_text(out / "mechanism.md", "\n".join(sweep_table(sweeps)) + "\n")
    print(f"{len(names)} readings x {args.episodes} episodes per cell in "
          f"{time.perf_counter() - start:.0f} s -> {path}")
    return 0


def cmd_docs_baselines(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.docs import write_baselines_doc

    out = prepare_output_file(Path(args.out), (".md",), "--out")
    print(f"baselines -> {write_baselines_doc(out, args.episodes, args.seed)}")
    return 0


def cmd_docs_study(args: argparse.Namespace) -> int:
    from avmc.experiments.docs import update_study_doc

    studies = {}
    for item in _items(args.study):
        scale, _, folder = item.partition("=")
        if not folder:
            raise UsageError(f"--study: expected SCALE=FOLDER, got {item!r}")
        studies[scale] = Path(folder)
    for target in args.out:
        print(f"study sections -> {update_study_doc(Path(target), studies)}")
    return 0


def _make_advisor(args: argparse.Namespace, env_config):
    from avmc.llm.advisors import make_advisor
    from avmc.llm.shaping import gain_limits

    return make_advisor(args.llm, gain_limits(env_config.gain_box()), model=args.llm_model,
                        base_url=args.llm_base_url, priority=args.priority,
                        protocol=args.llm_protocol)


def cmd_advise(args: argparse.Namespace) -> int:
    import json

    from avmc.envs.reach import EnvConfig

    feedback = None
    if args.feedback is not None:
        from avmc.experiments.refine import feedback_of_run

        _inference_threads()
        feedback, env_config = feedback_of_run(Path(args.feedback), args.episodes, args.seed)
    else:
        env_config = EnvConfig(configuration=args.nodes or "4-6-E")
    advisor = _make_advisor(args, env_config)
    stage = 1 if feedback is None else feedback.stage + 1
    if args.tasks_file is not None:
        return _advise_batch(args, advisor, feedback, stage)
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


def _advise_batch(args: argparse.Namespace, advisor, feedback, stage: int) -> int:
    """One JSON Guidance per line of --tasks-file, in order (the encoder loads once)."""
    import json

    path = Path(args.tasks_file)
    try:
        tasks = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"--tasks-file {path} cannot be read: {err}") from None
    if not tasks:
        raise InputError(f"--tasks-file {path} holds no task (one per line)")
    many = getattr(advisor, "advise_many", None)
    calls = many(tasks, feedback, stage) if many else [advisor.advise(t, feedback, stage)
                                                       for t in tasks]
    for task, call in zip(tasks, calls, strict=True):
        record = {"task": task, **call.parsed().model_dump(mode="json")}
        if args.explain:
            record["explanation"] = call.explanation
        print(json.dumps(record))
    return 0


def cmd_refine(args: argparse.Namespace) -> int:
    from avmc.experiments.refine import StageStart, refine
    from avmc.rl.config import build_config

    overrides, source = _training_overrides(args)
    config = build_config({**overrides, "seed": args.seed}, source)
    if not args.task.strip():
        raise UsageError("--task must describe the task")
    advisor = _make_advisor(args, config.env)  # fails here, before any work, without a key
    out = _out_dir(args.out, "refinement folder")
    start = StageStart(args.start, args.start_trials, args.start_episodes)
    results = refine(out, config, args.stages, args.task, advisor,
                     eval_episodes=args.eval_episodes, eval_seed=args.seed, start=start)
    print(f"{len(results)} stages -> {out / 'refine.json'}")
    return 0


# ----------------------------------------------------------------------------- the parser
def build_parser() -> argparse.ArgumentParser:
    from avmc.experiments.start import START_MODES, StageStart

    parser = _Parser(prog="avmc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def run_options(p: argparse.ArgumentParser, out_help: str, seed: bool = True) -> None:
        if seed:
            p.add_argument("--seed", type=_seed, default=0)
        p.add_argument("--out", required=True, help=out_help)

    controller_help = ("hand-tuned, best-fixed, a fixed-gain JSON file, or a training run "
                       "folder / model .zip")

    p = sub.add_parser("eval", help="evaluate a controller on held-out scenarios")
    env_options(p)
    p.add_argument("--controller", default="hand-tuned", help=controller_help)
    p.add_argument("--episodes", type=_positive_int, default=30)
    run_options(p, "output folder (metrics.json, traces.npz)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("tune-baseline", help="search the best constant gains (CMA-ES)")
    env_options(p, nodes_default="4-6-E")
    p.add_argument("--trials", type=_positive_int, default=200)
    p.add_argument("--episodes-per-trial", type=_positive_int, default=8)
    run_options(p, "output folder (best_fixed.json)")
    p.set_defaults(func=cmd_tune_baseline)

    p = sub.add_parser("shaped-optimum",
                       help="the best constant gains under a task's shaped reward (eq. 11) "
                            "beside eq. 9's best-fixed, held-out")
    llm_options(p)
    env_options(p, nodes_default="E")
    p.add_argument("--trials", type=_positive_int, default=StageStart.trials,
                   help="CMA-ES trials")
    p.add_argument("--episodes-per-trial", type=_positive_int, default=StageStart.episodes,
                   help="training scenarios per trial")
    p.add_argument("--episodes", type=_positive_int, default=30, help="held-out episodes")
    run_options(p, "output folder (optimum.json)")
    p.set_defaults(func=cmd_shaped_optimum)

    p = sub.add_parser("train", help="train PPO or Lyapunov PPO (one run per seed)")
    env_options(p)
    training_options(p, algo_default=None)
    p.add_argument("--seeds", nargs="+", action="extend", default=None,
                   help="e.g. 0-4 or 0 2 5 (default 0)")
    p.add_argument("--jobs", type=_positive_int, default=1, help="runs in parallel")
    p.add_argument("--out", default=None, help="run folder (one seed-N folder per seed)")
    p.add_argument("--resume", default=None,
                   help="continue the runs in this folder (--steps may extend them)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("plot", help="figures from run folders")
    plots = p.add_subparsers(dest="figure", required=True, parser_class=_Parser)
    q = plots.add_parser("curves", help="learning curves, mean and 95 %% CI over seeds")
    q.add_argument("runs", nargs="+", help="run folders (each with seed-N folders or one run)")
    q.add_argument("--out", default="curves.png")
    q.set_defaults(func=cmd_plot_curves)
    q = plots.add_parser("actions", help="the gains, alpha, beta and std the policy chose over "
                                         "training (updates.csv)")
    q.add_argument("runs", nargs="+", help="run folders (each with seed-N folders or one run)")
    q.add_argument("--out", default="actions.png")
    q.set_defaults(func=cmd_plot_actions)

    p = sub.add_parser("advise", help="print the Guidance the advisor would return")
    llm_options(p)
    p.add_argument("--nodes", "--config", dest="nodes", type=_configuration, default=None)
    p.add_argument("--feedback", default=None, help="a finished run (or stage) folder to judge")
    p.add_argument("--episodes", type=_positive_int, default=10,
                   help="held-out episodes evaluated for --feedback")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--json", action="store_true", help="print the Guidance as JSON")
    p.add_argument("--tasks-file", default=None,
                   help="a file of tasks, one per line: print one JSON Guidance per line")
    p.add_argument("--explain", action="store_true",
                   help="also the cue priorities and the rule behind each label")
    p.set_defaults(func=cmd_advise)

    p = sub.add_parser("refine", help="LLM-guided training in stages (Stage 1 -> 2 -> 3)")
    llm_options(p)
    env_options(p, nodes_default="4-6-E")
    training_options(p, algo_default="lyapunov-ppo")
    p.add_argument("--stages", type=_positive_int, default=3)
    p.add_argument("--eval-episodes", type=_positive_int, default=30)
    p.add_argument("--start", choices=START_MODES, default=StageStart.mode,
                   help="where Stage 1's policy starts: the best constant gains under its "
                        "shaped reward (default), or the training config's initial_action")
    p.add_argument("--start-trials", type=_positive_int, default=StageStart.trials,
                   help="CMA-ES trials of the shaped-optimum search")
    p.add_argument("--start-episodes", type=_positive_int, default=StageStart.episodes,
                   help="training scenarios per trial of the shaped-optimum search")
    run_options(p, "refinement folder")
    p.set_defaults(func=cmd_refine)

    p = sub.add_parser("certify", help="check Lyapunov candidates of a trained run")
    env_options(p)
    p.add_argument("--controller", required=True,
                   help="a run folder (the learned critic is checked if it is lyapunov-ppo)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="fresh rollouts")
    p.add_argument("--states", type=_positive_int, default=1000, help="workspace states")
    run_options(p, "output folder (certificate.json)")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser("robustness", help="metrics against unknown disturbances")
    env_options(p)
    p.add_argument("--controller", nargs="+", action="extend", default=None,
                   help="one or more: hand-tuned, best-fixed, a gain file or a run folder "
                        "(default: hand-tuned and best-fixed)")
    p.add_argument("--episodes", type=_positive_int, default=20)
    p.add_argument("--filters", nargs="+", default=["none", "tank"], help="none and/or tank")
    run_options(p, "output folder")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("reproduce", help="the paper's study end to end, with REPORT.md")
    llm_options(p)
    env_options(p)
    p.add_argument("--scale", choices=("smoke", "quick", "full"), default="quick")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--jobs", type=_positive_int, default=2, help="jobs in parallel")
    p.add_argument("--ray-address", default=None, help="an existing Ray cluster")
    run_options(p, "study folder", seed=False)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("schedule", help="tune state-dependent gain laws (CMA-ES) and evaluate "
                                        "them: the headroom of adaptation")
    env_options(p, nodes_default="4-6-E")
    p.add_argument("--law", nargs="+", default=["constant", "distance"],
                   help="one or more of constant, distance, distance-speed, time, "
                        "distance-time, contact, fragility, distance-fragility "
                        "(experiments/schedules.py)")
    p.add_argument("--trials", type=_positive_int, default=400)
    p.add_argument("--episodes-per-trial", type=_positive_int, default=8,
                   help="training scenarios per CMA-ES trial")
    p.add_argument("--episodes", type=_positive_int, default=30, help="held-out episodes")
    run_options(p, "output folder (headroom.json)")
    p.set_defaults(func=cmd_schedule)

    p = sub.add_parser("sweep", help="the paper's mechanism claims under fixed gains, per "
                                     "reading")
    p.add_argument("--reading", nargs="+", default=["all"],
                   help=f"one or more of {', '.join(READINGS)}, or all (default)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="held-out episodes per cell")
    run_options(p, "output folder (sweep-<reading>.json, mechanism.md)", seed=False)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("train-reader", help="train the offline advisor's task reader on the "
                                            "corpus (llm/corpus) and score it")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--texts", type=_positive_int, default=3000, help="generated training texts")
    p.add_argument("--handwritten-weight", type=int, default=30,
                   help="repetitions of each hand-written training text (0: generated only)")
    p.add_argument("--cross-validate", action="store_true",
                   help="print the leave-one-set-out scores that chose the weight; train nothing")
    p.add_argument("--out", default="src/avmc/llm/reader.npz")
    p.set_defaults(func=cmd_train_reader)

    p = sub.add_parser("docs", help="regenerate the numbers in the docs from runs")
    docs = p.add_subparsers(dest="page", required=True, parser_class=_Parser)
    q = docs.add_parser("baselines", help="docs/baselines.md, evaluated now")
    q.add_argument("--episodes", type=_positive_int, default=50)
    q.add_argument("--seed", type=_seed, default=0)
    q.add_argument("--out", default="docs/baselines.md")
    q.set_defaults(func=cmd_docs_baselines)
    q = docs.add_parser("study", help="the marked study sections of docs/study.md")
    q.add_argument("--study", nargs="+", required=True, help="SCALE=FOLDER of finished studies")
    q.add_argument("--out", nargs="+", default=["docs/study.md"])
    q.set_defaults(func=cmd_docs_study)

    p = sub.add_parser("render", help="render one held-out episode to MP4/GIF/PNG")
    env_options(p)
    p.add_argument("--controller", default="hand-tuned", help=controller_help)
    run_options(p, "FILE.mp4, FILE.gif or FILE.png")
    p.set_defaults(func=cmd_render)
    return parser


def _fail(message: str, status: int) -> int:
    from avmc.evaluation.records import redact

    print(f"avmc: error: {redact(message)}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: offscreen rendering without X
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (UsageError, InputError) as err:
        return _fail(str(err), 2)
    except ValidationError as err:
        return _fail(validation_message(err, "settings"), 2)
    except KeyboardInterrupt as err:
        return _fail(f"interrupted{': ' + str(err) if str(err) else ''}", 130)
    except OSError as err:
        if err.errno in MACHINE_ERRNOS:
            where = f" ({err.filename})" if err.filename else ""
            return _fail(f"{err.strerror}{where}", 1)
        raise


if __name__ == "__main__":
    sys.exit(main())
