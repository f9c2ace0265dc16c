"""The ``avmc`` command line: evaluate, tune and render fixed-gain VMC controllers.

Bad arguments end with one line on stderr that says what is wrong and what is allowed, and exit
status 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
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


def resolve_controller(name: str, configuration: str):
    """(policy factory taking the env, description) for a controller name or a file path."""
    from avmc.experiments.baselines import constant_policy, hand_tuned_action, load_fixed_action

    if name == "hand-tuned":
        return (lambda env: constant_policy(hand_tuned_action(env.gain_box))), {"controller": name}
    path = None if name == "best-fixed" else Path(name)
    if path is not None and not path.is_file():
        raise UsageError(f"controller {name!r} is neither one of {', '.join(CONTROLLERS)} "
                         f"nor an existing file")
    try:
        record = load_fixed_action(path, configuration)
    except (ValueError, json.JSONDecodeError) as err:
        raise UsageError(str(err)) from None
    def factory(env):
        action = record.get("action")
        if action is None:  # a hand-written file of gains in SI units
            action = _gains_to_action(env.gain_box, record["gains"], name)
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
    from avmc.experiments.evaluate import evaluate
    from avmc.experiments.manifest import manifest

    factory, described = resolve_controller(args.controller, args.config)
    start = time.perf_counter()
    result = evaluate(factory, {"configuration": args.config, "torque_limit": args.torque_limit},
                      args.episodes, args.seed, policy_needs_env=True)
    wall = time.perf_counter() - start
    path = result.save(args.out, {**described,
                                  "manifest": manifest(args.seed, wall, episodes=args.episodes)})
    s = result.summary
    print(f"{args.controller} on {args.config}: final error {s['final_error_m']['mean']:.4f} m, "
          f"reach time {s['reach_time_s']['mean']:.3f} s, success {s['success_rate']['mean']:.2f}, "
          f"peak F_rep {s['peak_force_n']['mean']:.1f} N, return {s['return']['mean']:.1f} "
          f"({args.episodes} episodes, {wall:.1f} s) -> {path}")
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
    from avmc.experiments.render import FRAME_EVERY_STEPS, write_video
    from avmc.robot.scenario import sample_scenarios

    suffix = Path(args.out).suffix
    if suffix not in (".mp4", ".gif", ".png"):
        raise UsageError(f"--out must end in .mp4, .gif or .png, got {args.out!r}")
    factory, _ = resolve_controller(args.controller, args.config)
    env = ReachEnv(configuration=args.config, torque_limit=args.torque_limit,
                   render_mode="rgb_array")
    policy = factory(env)
    scenario = sample_scenarios(1, args.seed, "eval", env.distribution)[0]
    obs, _ = env.reset(options={"scenario": scenario})
    frames = [env.render()]
    error = math.nan
    for t in range(env.config.episode_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        error = info["error_m"]
        if t % FRAME_EVERY_STEPS == FRAME_EVERY_STEPS - 1:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    path = write_video(frames, Path(args.out))
    print(f"rendered {len(frames)} frames ({args.controller}, {args.config}, seed {args.seed}, "
          f"final error {error:.3f} m) -> {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avmc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p: argparse.ArgumentParser, controller: bool = True) -> None:
        p.add_argument("--config", type=_configuration, default="4-6-E",
                       help=f"node configuration: {', '.join(CONFIGURATIONS)} (default 4-6-E)")
        p.add_argument("--seed", type=_seed, default=0)
        p.add_argument("--torque-limit", choices=("paper", "franka"), default="paper")
        if controller:
            p.add_argument("--controller", default="hand-tuned",
                           help="hand-tuned, best-fixed, or a fixed-gain JSON file")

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

    p = sub.add_parser("render", help="render one held-out episode to MP4/GIF/PNG")
    common(p)
    p.add_argument("--out", required=True, help="FILE.mp4, FILE.gif or FILE.png")
    p.set_defaults(func=cmd_render)
    return parser


def main(argv: list[str] | None = None) -> int:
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
