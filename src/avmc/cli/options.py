"""What every command shares: the parser class, value types, option groups and their reading."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from avmc.control.configuration import CONFIGURATIONS, DEFAULT_CONFIGURATION, NodeConfiguration
from avmc.control.references import NODE_REFERENCES
from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.families import FAMILY_SETTINGS
from avmc.envs.readings import DEFAULT_READING, READINGS
from avmc.errors import InputError

__all__ = ["Parser", "UsageError", "env_choice", "env_options", "items", "llm_options",
           "make_advisor", "out_dir", "positive_int", "run_options", "seed", "seeds",
           "training_options"]


class UsageError(Exception):
    """A problem with the command line itself: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """One line on an error, and an unknown option named before a missing required one."""

    def error(self, message: str) -> None:  # one line instead of usage + message
        raise UsageError(message)

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        unknown = self._first_unknown_option(args)
        if unknown is not None:
            what = "options" if " " in self.prog else "commands"
            raise UsageError(f"unrecognized argument {unknown!r} ({self.prog} --help lists the "
                             f"{what})")
        return super().parse_known_args(args, namespace)

    def _first_unknown_option(self, args: list[str]) -> str | None:
        """The first option this parser does not know, among the arguments that are its own
        (up to its subcommand, if it has subcommands)."""
        commands = self._subparsers is not None
        for token in args:
            if token == "--":
                return None
            parsed = self._parse_optional(token)
            if parsed is None:  # a positional or a value
                if commands:
                    return None
                continue
            found = parsed[0] if isinstance(parsed, tuple) else parsed[0][0]  # 3.11 / 3.12+
            if found is None and not token.lstrip("-")[:1].isdigit():
                return token.split("=", 1)[0]
        return None


# ----------------------------------------------------------------------------- value types
def configuration(name: str) -> str:
    try:
        return NodeConfiguration.parse(name).name
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _quoted(text: str, chars: int = 40) -> str:  # a huge argument is not echoed whole
    return repr(text if len(text) <= chars else text[:chars] + "...")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {_quoted(text)}")
    return value


# what one command may be asked for: more is a typo or runs for days with nothing to show
# (an evaluation keeps ~0.4 MB a held-out episode)
MAX_EPISODES, MAX_TRIALS, MAX_STAGES, MAX_JOBS, MAX_STATES = 5_000, 10_000, 100, 1_024, 10**6


def at_most(limit: int, what: str) -> Callable[[str], int]:
    """A positive integer of at most ``limit`` (``what`` names it in the error)."""

    def parse(text: str) -> int:
        value = positive_int(text)
        if value > limit:
            raise argparse.ArgumentTypeError(f"expected at most {limit} {what}, got "
                                             f"{_quoted(text)}")
        return value

    parse.__name__ = what.replace(" ", "_")
    return parse


episodes = at_most(MAX_EPISODES, "episodes")
trials = at_most(MAX_TRIALS, "trials")
stages = at_most(MAX_STAGES, "stages")
jobs = at_most(MAX_JOBS, "jobs")
states = at_most(MAX_STATES, "states")


def steps(text: str) -> int:
    """A step budget: a positive integer, or 0 (a conditioned run's distilled start alone; the
    training config refuses 0 for any other run)."""
    value = 0 if text.strip() == "0" else positive_int(text)
    if value > 10**9:
        raise argparse.ArgumentTypeError(f"expected at most 1000000000 steps, got {text!r}")
    return value


MAX_TASK_CHARS = 10_000  # a task is a paragraph: the reader takes seconds per 10 kB


def task(text: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as err:  # bytes of no UTF-8 text, passed through as surrogates
        byte = ord(text[err.start]) - 0xDC00
        raise argparse.ArgumentTypeError(
            f"expected UTF-8 text, got a byte no UTF-8 text holds (0x{byte:02x} at "
            f"character {err.start + 1})" if 0 <= byte < 256 else
            f"expected UTF-8 text, got an unpaired surrogate at character {err.start + 1}"
        ) from None
    if len(text) > MAX_TASK_CHARS:
        raise argparse.ArgumentTypeError(f"expected a task of at most {MAX_TASK_CHARS} "
                                         f"characters, got {len(text)}")
    return text


def url(text: str) -> str:
    from urllib.parse import urlparse

    from avmc.llm.advisors import public_url

    parsed = urlparse(text)
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        raise argparse.ArgumentTypeError(f"expected an http(s) URL like "
                                         f"http://localhost:11434/v1, got {public_url(text)!r}")
    return text


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 2**32 - 1:
        raise argparse.ArgumentTypeError(f"expected a seed >= 0 (and at most {2**32 - 1}), "
                                         f"got {text!r}")
    return value


def items(values: list[str] | None) -> list[str]:
    """The items of a list option: every value split at commas, empty ones dropped."""
    return [item for value in values or () for item in value.split(",") if item]


MAX_SEEDS = 1000  # runs one command may train
MAX_SEED = 2**32 - 1  # what numpy's and torch's generators take


def seeds(values: list[str]) -> list[int]:
    """"0-4" -> [0, 1, 2, 3, 4]; "0,3,7" or "0 3 7" -> [0, 3, 7]; each seed once, at most
    MAX_SEEDS of them, each in [0, MAX_SEED]."""
    found: list[int] = []
    for item in items(values):
        try:
            if "-" in item[1:]:
                low, high = (int(x) for x in item.split("-", 1))
                if high < low:
                    raise UsageError(f"--seeds: the range {item!r} runs backwards; write "
                                     f"{high}-{low}")
                if high - low + 1 + len(found) > MAX_SEEDS:
                    raise UsageError(f"--seeds: more than {MAX_SEEDS} seeds ({item!r})")
                found += list(range(low, high + 1))
            else:
                found.append(int(item))
        except ValueError:
            raise UsageError(f"--seeds: expected seeds like 0-4, 0,2,5 or 3, got {item!r}") \
                from None
    if not found or min(found) < 0 or max(found) > MAX_SEED:
        raise UsageError(f"--seeds: expected seeds >= 0 (and at most {MAX_SEED}), got "
                         f"{' '.join(values)!r}")
    if len(found) > MAX_SEEDS:
        raise UsageError(f"--seeds: more than {MAX_SEEDS} seeds")
    repeated = sorted(s for s, n in Counter(found).items() if n > 1)
    if repeated:
        raise UsageError(f"--seeds: seed {repeated[0]} is given twice; each seed trains one "
                         f"run folder")
    return found


# ----------------------------------------------------------------------------- option groups
def nodes_option(p: argparse.ArgumentParser, default: str | None = None) -> None:
    shown = default or f"{DEFAULT_CONFIGURATION}, or the one a trained policy was trained on"
    p.add_argument("--nodes", dest="nodes", type=configuration, default=default,
                   help=f"node configuration: {', '.join(CONFIGURATIONS)} (default {shown})")
    # the old spelling, still accepted but not shown: "--config" reads like --config-file
    p.add_argument("--config", dest="nodes", type=configuration, default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)


def env_options(p: argparse.ArgumentParser, nodes_default: str | None = None,
                swept: bool = False) -> None:
    """The environment: node configuration, readings, torque limit, passivity filter.
    ``swept``: a command that sweeps the configurations and readings itself (``avmc sweep``)
    takes the rest only."""
    default = {name: field.default for name, field in EnvConfig.model_fields.items()}
    if not swept:
        nodes_option(p, nodes_default)
        p.add_argument("--reading", choices=tuple(READINGS), default=None,
                       help=f"the reading of the paper's text (docs/design-choices.md; default: "
                            f"a trained run's own, else {DEFAULT_READING}): where links 4 and 6 "
                            f"are pulled and which torque eq. 9 charges")
        p.add_argument("--node-reference", choices=NODE_REFERENCES, default=None,
                       help="where links 4 and 6 are pulled (overrides the reading's)")
        p.add_argument("--torque-term", choices=("total", "task"), default=None,
                       help="the torque eq. 9 charges: total (with gravity) or task (overrides "
                            "the reading's)")
    p.add_argument("--torque-limit", choices=("paper", "franka"), default=None,
                   help=f"torque limits (default: a trained run's own, else "
                        f"{default['torque_limit']})")
    p.add_argument("--safety-filter", choices=("tank", "none"), default=None,
                   help=f"passivity filter (default: a trained run's own, else "
                        f"{default['safety_filter']})")
    p.add_argument("--lambda-torque", type=non_negative_float, default=None,
                   help=f"eq. 9's torque weight (default: a trained run's own, else "
                        f"{default['lambda_torque']:g})")
    p.add_argument("--lambda-force", type=non_negative_float, default=None,
                   help=f"eq. 9's force weight (default: a trained run's own, else "
                        f"{default['lambda_force']:g})")
    p.add_argument("--family", choices=tuple(FAMILY_SETTINGS), default=None,
                   help="task family (docs/training.md; default: a trained run's own, else "
                        "paper): fragile draws each obstacle's cost of being pressed; "
                        "dynamic moves the target and the obstacle within an episode, with an "
                        "actuation delay, a payload and friction")


def env_choice(args: argparse.Namespace, reading: bool = True,
               configuration: bool = True) -> EnvChoice:
    """The env the command line chose (envs/config.py says in which order it applies)."""
    settings = {k: getattr(args, k, None) for k in ("node_reference", "torque_term",
                                                     "torque_limit", "safety_filter",
                                                     "lambda_torque", "lambda_force")}
    return EnvChoice(family=getattr(args, "family", None),
                     reading=args.reading if reading else None, settings=settings,
                     configuration=args.nodes if configuration else None)


def normalisation_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vecnormalize", metavar="FILE|none", default=None,
                   help="a trained policy's VecNormalize statistics (default: the file beside "
                        "the model); none: it takes raw observations")


def llm_options(p: argparse.ArgumentParser, conditioned: bool = False) -> None:
    """The advisor's options; ``conditioned``: for a command that holds a conditioned policy
    at a task (no default task, and ``--guidance FILE.json`` instead of a text)."""
    from avmc.experiments.spec import DEFAULT_TASK

    if conditioned:
        p.add_argument("--task", type=task, default=None,
                       help="the task a conditioned policy (avmc train --conditioned) serves, "
                            "in natural language, read by the advisor")
        p.add_argument("--guidance", default=None,
                       help="or the Guidance it serves, a JSON file (avmc advise writes one)")
    else:
        p.add_argument("--task", type=task, default=DEFAULT_TASK,
                       help="the task in natural language")
    p.add_argument("--llm", choices=("offline", "openai", "local"), default="offline",
                   help="advisor backend (default offline: rules + sentence encoder; local: "
                        "Gemma 3 270M here, the 'local' extra)")
    p.add_argument("--llm-model", default=None, help="chat model (default gpt-4o)")
    p.add_argument("--llm-base-url", type=url, default=None,
                   help="OpenAI-compatible endpoint, e.g. http://localhost:11434/v1")
    p.add_argument("--llm-protocol", choices=("guidance", "classify"), default="guidance",
                   help="what the model writes: the whole Guidance, or only the task's "
                        "priority and the labels (the offline rules do the rest; for small "
                        "local models)")
    p.add_argument("--priority", default=None,
                   help="override the offline reading of the task: safety, compliance, "
                        "efficiency, or weights like safety=0.6,efficiency=0.4")


def training_options(p: argparse.ArgumentParser, algo_default: str | None,
                     fallback: str = "ppo") -> None:
    """--algo (``algo_default``: what it is when not given; None: the config file's, else
    ``fallback``, applied by the command), --steps, --config-file."""
    p.add_argument("--algo", choices=("ppo", "lyapunov-ppo"), default=algo_default,
                   help="the learner (default: the config file's, else "
                        f"{algo_default or fallback})")
    p.add_argument("--steps", type=steps, default=None,
                   help="environment steps per run (default 300000)")
    p.add_argument("--config-file", default=None, help="TOML or YAML training overrides")


def run_options(p: argparse.ArgumentParser, out_help: str, with_seed: bool = True) -> None:
    if with_seed:
        p.add_argument("--seed", type=seed, default=0, help="seed of the held-out scenarios "
                                                            "and of any search (default 0)")
    p.add_argument("--out", required=True, help=out_help)


# ----------------------------------------------------------------------------- helpers
def out_dir(path: str, what: str = "output folder") -> Path:
    from avmc.evaluation.records import prepare_output_dir

    return prepare_output_dir(Path(path), what)


@contextmanager
def locked_out_dir(path: str, what: str = "output folder") -> Iterator[Path]:
    """:func:`out_dir`, held (``.lock``) while the block runs: a second command writing the
    same folder at the same time is refused in one line, as a run folder's is."""
    from avmc.evaluation.records import folder_lock

    out = out_dir(path, what)
    with folder_lock(out, what):
        yield out


def inference_threads() -> None:
    """One torch thread for batch-1 inference: with another process on the cores the thread
    pool made evaluation 20x slower (15.6 s vs 0.84 s, 3 episodes)."""
    from avmc.rl.policy import set_torch_threads

    set_torch_threads(1)


def controller(name: str, args: argparse.Namespace):
    """The ``--controller`` a command evaluates, in the env its options chose."""
    from avmc.experiments.controllers import is_trained, resolve_controller

    if is_trained(name):
        inference_threads()
    elif getattr(args, "task", None) is not None or getattr(args, "guidance", None) is not None:
        raise UsageError(f"{name} is a fixed-gain controller: it reads no --task or --guidance "
                         f"(a policy trained with avmc train --conditioned does)")
    resolved = resolve_controller(name, env_choice(args), getattr(args, "vecnormalize", None),
                                  guidance=lambda env: task_guidance(args, env))
    for note in resolved.notes:
        print(f"avmc: note: {note}", file=sys.stderr)
    return resolved


def task_guidance(args: argparse.Namespace, env):
    """The Guidance of ``--guidance FILE`` or of ``--task`` read by the ``--llm`` advisor for the
    env ``env``, or None if neither is given (its priorities said on stderr)."""
    from avmc.llm.guidance import GuidanceError, guidance_from_file
    from avmc.llm.shaping import gain_limits

    path, text = getattr(args, "guidance", None), getattr(args, "task", None)
    if path is not None and text is not None:
        raise UsageError("give --task or --guidance, not both")
    if path is not None:
        try:
            raw = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise InputError(f"--guidance {path}: cannot read it ({type(err).__name__})") from None
        try:
            guidance, notes = guidance_from_file(raw, gain_limits(env.gain_box()))
        except GuidanceError as err:
            raise InputError(f"--guidance {path} is not a Guidance: {err}") from None
    elif text is not None:
        call = make_advisor(args, env).advise(text, None, 1)
        guidance, notes = call.parsed(), call.notes
    else:
        return None
    for note in notes:
        print(f"avmc: note: {note}", file=sys.stderr)
    if guidance.priorities:
        shares = ", ".join(f"{k} {v:.2f}" for k, v in guidance.priorities.items())
        print(f"avmc: the policy serves priorities {shares}", file=sys.stderr)
    return guidance


def make_advisor(args: argparse.Namespace, env):
    """The advisor of the ``--llm`` options for the env ``env`` (an EnvConfig)."""
    from avmc.llm.advisors import make_advisor as make
    from avmc.llm.shaping import gain_limits

    return make(args.llm, gain_limits(env.gain_box()), model=args.llm_model,
                base_url=args.llm_base_url, priority=args.priority, protocol=args.llm_protocol)
