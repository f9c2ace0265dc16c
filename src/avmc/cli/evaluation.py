"""Commands that evaluate, tune or check controllers: eval, tune-baseline, shaped-optimum,
render, certify, robustness, schedule, sweep."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from avmc.cli.options import (
    UsageError,
    controller,
    env_choice,
    env_options,
    episodes,
    inference_threads,
    items,
    llm_options,
    locked_out_dir,
    make_advisor,
    normalisation_option,
    run_options,
    states,
    trials,
)
from avmc.control.configuration import DEFAULT_CONFIGURATION
from avmc.envs.readings import READINGS
from avmc.errors import require_extras

__all__ = ["add_commands"]

CONTROLLER_HELP = ("hand-tuned, best-fixed, a fixed-gain JSON file, or a training run folder / "
                   "model .zip")


def cmd_eval(args: argparse.Namespace) -> int:
    from avmc.evaluation.evaluate import evaluate, merge_evaluations
    from avmc.evaluation.manifest import manifest

    def refuse_a_finished_folder() -> None:
        if (Path(args.out) / "metrics.json").exists() and not args.overwrite:
            raise UsageError(f"--out {args.out} holds an evaluation (metrics.json); choose "
                             f"another folder or pass --overwrite")

    refuse_a_finished_folder()
    chosen = controller(args.controller, args)
    with locked_out_dir(args.out, "evaluation folder") as out:
        refuse_a_finished_folder()  # again: another eval may have finished while we loaded
        start = time.perf_counter()
        result = merge_evaluations([evaluate(factory, chosen.env, args.episodes, args.seed,
                                             policy_needs_env=True)
                                    for factory in chosen.factories])
        wall = time.perf_counter() - start
        described = {"controllers": chosen.described, "policies": len(chosen.factories)}
        path = result.save(out, {**described,
                                 "manifest": manifest(args.seed, wall, episodes=args.episodes)})
    s = result.summary
    print(f"{args.controller} on {chosen.env.configuration}: final error "
          f"{s.final_error_m.mean:.4f} m, reach time {s.reach_time_s.mean:.3f} s, success "
          f"{s.success_rate.mean:.2f}, peak F_rep {s.peak_force_n.mean:.1f} N, return "
          f"{s.episode_return.mean:.1f} ({len(chosen.factories)} x {args.episodes} "
          f"episodes, {wall:.1f} s) -> {path}")
    return 0


def cmd_tune_baseline(args: argparse.Namespace) -> int:
    from avmc.evaluation.manifest import manifest
    from avmc.evaluation.records import write_json
    from avmc.experiments.tuning import tune_fixed_gains

    require_extras("tune")
    env = env_choice(args).apply()
    with locked_out_dir(args.out) as out:
        record = tune_fixed_gains(env, args.trials, args.seed, args.episodes_per_trial, log=print)
        record["manifest"] = manifest(args.seed, record["wall_time_s"])
        path = write_json(out / "best_fixed.json", record)
        gains = ", ".join(f"{k}={v:.3g}" for k, v in record["gains"].items())
        print(f"best fixed gains for {env.configuration}: {gains} (train return "
              f"{record['train_mean_return']:.1f}, {args.trials} trials) -> {path}")
        return 0


def cmd_shaped_optimum(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import write_json
    from avmc.experiments.optimum import diagnose_guidance, summary_rows

    require_extras("llm", "tune")
    env = env_choice(args).apply()
    if not args.task.strip():
        raise UsageError("--task must describe the task")
    call = make_advisor(args, env).advise(args.task, None, 1)
    with locked_out_dir(args.out) as out:
        record = diagnose_guidance(call.parsed(), env, args.trials, args.episodes_per_trial,
                                   args.episodes, search_seed=args.seed + 1, eval_seed=args.seed,
                                   log=print)
        record["task"] = args.task
        path = write_json(out / "optimum.json", record)
        print(f"{env.configuration}, {args.episodes} held-out episodes; R^LLM under Stage 1's "
              f"Guidance of the task")
        print("\n".join(summary_rows(record)))
        print(f"-> {path}")
        return 0


def cmd_render(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.evaluation.video import VIDEO_SUFFIXES, render_held_out

    require_extras("video")
    out = prepare_output_file(Path(args.out), VIDEO_SUFFIXES, "--out")
    chosen = controller(args.controller, args)
    path, frames, error = render_held_out(chosen.factories[0], chosen.env, args.seed, out)
    print(f"rendered {frames} frames ({args.controller}, {chosen.env.configuration}, seed "
          f"{args.seed}, final error {error:.3f} m) -> {path}")
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from avmc.experiments.plots import plot_certificate
    from avmc.rl.certificate import certificate_tables, certify_run
    from avmc.rl.run import run_folders

    require_extras("rl", "plot")
    inference_threads()
    with locked_out_dir(args.out) as out:
        seeds = run_folders(Path(args.controller))
        rows, saved = [], []
        for folder in seeds:  # every seed; one folder of out per seed where there are several
            where = out / folder.name if len(seeds) > 1 else out
            report, path, run = certify_run(folder, where, args.episodes, args.states,
                                            args.seed, env_choice(args, configuration=False))
            rows.append((str(run), asdict(report)))
            saved += [path, plot_certificate(report, where / "certificate.png")]
        print("\n".join(certificate_tables(rows)))
        print("-> " + ", ".join(str(p) for p in saved))
        return 0


def cmd_robustness(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import write_text
    from avmc.experiments.controllers import is_trained
    from avmc.experiments.plots import plot_robustness
    from avmc.experiments.robustness import markdown_table, robustness, write_rows

    require_extras("plot")
    filters = tuple(items(args.filters))
    if not filters or not set(filters) <= {"none", "tank"}:
        raise UsageError(f"--filters must list none and/or tank, got {' '.join(args.filters)!r}")
    with locked_out_dir(args.out) as out:
        names = items(args.controller) or ["hand-tuned", "best-fixed"]
        # the nodes: --nodes, else those of the first trained run given, whatever the order
        # (the baselines then run on them too)
        resolved = {}
        for name in sorted(names, key=lambda n: not is_trained(n)):
            resolved[name] = chosen = controller(name, args)
            args.nodes = args.nodes or chosen.env.configuration
        controllers = [resolved[name] for name in names]
        start = time.perf_counter()
        rows = robustness(controllers, args.episodes, args.seed, filters)
        csv_path = write_rows(rows, out)
        write_text(out / "robustness.md", markdown_table(rows))
        figure = plot_robustness(rows, out / "robustness.png")
        print(f"{len(rows)} rows in {time.perf_counter() - start:.0f} s -> {csv_path}, "
              f"{out / 'robustness.md'}, {figure}")
        return 0


def cmd_schedule(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import write_json
    from avmc.experiments.schedules import LAWS, headroom

    laws = items(args.law)
    unknown = [law for law in laws if law not in LAWS]
    if unknown:
        raise UsageError(f"--law: unknown gain law {unknown[0]!r}; allowed: {', '.join(LAWS)}")
    require_extras("tune")
    env = env_choice(args).apply()
    with locked_out_dir(args.out) as out:
        rows = headroom(env, laws, args.trials, args.episodes, args.seed,
                        episodes_per_trial=args.episodes_per_trial)
        path = write_json(out / "headroom.json", rows)
        print(f"{len(rows)} gain laws -> {path}")
        return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from avmc.envs.config import EnvConfig
    from avmc.evaluation.manifest import manifest
    from avmc.evaluation.records import write_json, write_text
    from avmc.experiments.sweeps import fixed_gain_sweep, sweep_table

    names = list(READINGS) if "all" in items(args.reading) else items(args.reading)
    unknown = [n for n in names if n not in READINGS]
    if unknown or not names:
        raise UsageError(f"--reading: unknown reading {unknown[0] if unknown else ''!r}; "
                         f"allowed: all, {', '.join(READINGS)}")
    env = env_choice(args, reading=False, configuration=False).apply()  # each cell's reading
    with locked_out_dir(args.out) as out:                              # and nodes over it
        start = time.perf_counter()
        sweeps = {}
        # what each file was made with: the env settings under each cell's reading and nodes
        settings = {"env_config": env.model_dump(mode="json"), "episodes": args.episodes}
        for name in names:
            sweeps[name] = fixed_gain_sweep(name, args.episodes, env)
            write_json(out / f"sweep-{name}.json", {**sweeps[name].model_dump(), **settings})
            print(f"{name}: swept ({time.perf_counter() - start:.0f} s)")
        write_json(out / "manifest.json", manifest(None, time.perf_counter() - start,
                                                   readings=names, **settings))
        changed = {k: v for k, v in settings["env_config"].items()
                   if v != EnvConfig().model_dump(mode="json")[k]
                   and k not in ("node_reference", "torque_term", "configuration")}
        note = ("Env settings besides each cell's reading and nodes: "
                + (", ".join(f"`{k}` = {v}" for k, v in changed.items()) or "the defaults")
                + f"; {args.episodes} episodes per cell (manifest.json).\n\n")
        path = write_text(out / "mechanism.md", note + "\n".join(sweep_table(sweeps)) + "\n")
        print(f"{len(names)} readings x {args.episodes} episodes per cell in "
              f"{time.perf_counter() - start:.0f} s -> {path}")
        return 0


def add_commands(sub) -> None:
    """eval, tune-baseline, shaped-optimum, render, certify, robustness, schedule, sweep."""
    _add_evaluations(sub)
    _add_checks(sub)


def _add_evaluations(sub) -> None:
    from avmc.experiments.spec import TEXT_CONFIGURATION
    from avmc.experiments.start import StageStart

    p = sub.add_parser("eval", help="evaluate a controller on held-out scenarios")
    env_options(p)
    p.add_argument("--controller", default="hand-tuned", help=CONTROLLER_HELP)
    normalisation_option(p)
    llm_options(p, conditioned=True)
    p.add_argument("--episodes", type=episodes, default=30, help="held-out episodes")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an evaluation already in --out")
    run_options(p, "output folder (metrics.json, traces.npz)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("tune-baseline", help="search the best constant gains (CMA-ES)")
    env_options(p, nodes_default=DEFAULT_CONFIGURATION)
    p.add_argument("--trials", type=trials, default=200, help="CMA-ES trials")
    p.add_argument("--episodes-per-trial", type=episodes, default=8,
                   help="training scenarios per trial")
    run_options(p, "output folder (best_fixed.json)")
    p.set_defaults(func=cmd_tune_baseline)

    p = sub.add_parser("shaped-optimum",
                       help="the best constant gains under a task's shaped reward (eq. 11) "
                            "beside eq. 9's best-fixed, held-out")
    llm_options(p)
    env_options(p, nodes_default=TEXT_CONFIGURATION)
    p.add_argument("--trials", type=trials, default=StageStart.trials,
                   help="CMA-ES trials")
    p.add_argument("--episodes-per-trial", type=episodes, default=StageStart.episodes,
                   help="training scenarios per trial")
    p.add_argument("--episodes", type=episodes, default=30, help="held-out episodes")
    run_options(p, "output folder (optimum.json)")
    p.set_defaults(func=cmd_shaped_optimum)

    p = sub.add_parser("render", help="render one held-out episode to MP4/GIF/PNG")
    env_options(p)
    p.add_argument("--controller", default="hand-tuned", help=CONTROLLER_HELP)
    normalisation_option(p)
    llm_options(p, conditioned=True)
    run_options(p, "FILE.mp4, FILE.gif or FILE.png")
    p.set_defaults(func=cmd_render)


def _add_checks(sub) -> None:
    p = sub.add_parser("certify", help="check Lyapunov candidates of a trained run")
    env_options(p)
    p.add_argument("--controller", required=True,
                   help="a run folder (the learned critic is checked if it is lyapunov-ppo)")
    p.add_argument("--episodes", type=episodes, default=10, help="fresh rollouts")
    p.add_argument("--states", type=states, default=1000, help="workspace states")
    run_options(p, "output folder (certificate.json)")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser("robustness", help="metrics against unknown disturbances")
    env_options(p)
    p.add_argument("--controller", nargs="+", action="extend", default=None,
                   help="one or more: hand-tuned, best-fixed, a gain file or a run folder "
                        "(default: hand-tuned and best-fixed)")
    normalisation_option(p)
    p.add_argument("--episodes", type=episodes, default=20, help="held-out episodes")
    p.add_argument("--filters", nargs="+", default=["none", "tank"], help="none and/or tank")
    run_options(p, "output folder")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("schedule", help="tune state-dependent gain laws (CMA-ES) and evaluate "
                                        "them: the headroom of adaptation")
    env_options(p, nodes_default=DEFAULT_CONFIGURATION)
    p.add_argument("--law", nargs="+", default=["constant", "distance"],
                   help="one or more of constant, distance, distance-speed, time, "
                        "distance-time, contact, fragility, distance-fragility "
                        "(experiments/schedules.py)")
    p.add_argument("--trials", type=trials, default=400, help="CMA-ES trials")
    p.add_argument("--episodes-per-trial", type=episodes, default=8,
                   help="training scenarios per CMA-ES trial")
    p.add_argument("--episodes", type=episodes, default=30, help="held-out episodes")
    run_options(p, "output folder (headroom.json)")
    p.set_defaults(func=cmd_schedule)

    p = sub.add_parser("sweep", help="the paper's mechanism claims under fixed gains, per "
                                     "reading")
    p.add_argument("--reading", nargs="+", default=["all"],
                   help=f"one or more of {', '.join(READINGS)}, or all (default)")
    env_options(p, swept=True)
    p.add_argument("--episodes", type=episodes, default=10, help="held-out episodes per cell")
    run_options(p, "output folder (sweep-<reading>.json, mechanism.md)", with_seed=False)
    p.set_defaults(func=cmd_sweep)
