"""The avmc command line: train, evaluate, tune, render, refine and study adaptive VMC.

A thin parser over library calls, one module per group of commands (``evaluation``,
``training``, ``advice``, ``study``; what they share is in ``options``). Conventions, the same in
every subcommand:

* ``--nodes`` is the node configuration (E, 6-E, 4-6-E), a file of settings is ``--config-file``;
* a list option takes one or more values, space- or comma-separated, and may be repeated
  (``--seeds 0-4``, ``--seeds 0 2 5``, ``--controller hand-tuned runs/ppo``); integer lists
  accept ranges;
* the env options apply in one order (envs/config.py): a trained run's own settings (else the
  defaults), then ``--family``, then ``--reading``, then the single settings;
* outputs (``--out``) are checked before any work starts;
* a problem with the input ends with one line on stderr that says what is wrong and what is
  allowed, exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

from pydantic import ValidationError

from avmc.cli import advice, evaluation, study, training
from avmc.cli.options import Parser, UsageError
from avmc.errors import MACHINE_ERRNOS, InputError, missing_extra, validation_message
from avmc.evaluation.records import url_secrets_known

__all__ = ["UsageError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from avmc import __version__

    parser = Parser(prog="avmc", description=__doc__.splitlines()[0],
                    epilog="Each command's options: avmc COMMAND --help. Docs: README.md and "
                           "docs/ in the repository.")
    parser.add_argument("--version", action="version", version=f"avmc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser,
                                metavar="COMMAND")
    evaluation.add_commands(sub)
    training.add_commands(sub, Parser)
    advice.add_commands(sub)
    study.add_commands(sub, Parser)
    for action in sub._choices_actions:  # `avmc COMMAND --help` opens with its line
        command = sub.choices[action.dest]
        if not command.description:
            command.description = action.help[:1].upper() + action.help[1:] + "."
    return parser


def _fail(message: str, status: int) -> int:
    from avmc.evaluation.records import escape_controls, redact

    print(f"avmc: error: {escape_controls(redact(message), keep='')}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:  # bare `avmc`: the commands there are, as `avmc --help` lists them
        build_parser().print_help(sys.stderr)
        return 2
    try:
        args = build_parser().parse_args(argv)
        with url_secrets_known(getattr(args, "llm_base_url", None)):
            return args.func(args)
    except (UsageError, InputError) as err:
        return _fail(str(err), 2)
    except ValidationError as err:
        return _fail(validation_message(err, "settings"), 2)
    except ImportError as err:  # an optional extra is not installed: name it
        message = missing_extra(err)
        if message is None:
            raise
        return _fail(message, 2)
    except KeyboardInterrupt as err:
        return _fail(f"interrupted{': ' + str(err) if str(err) else ''}", 130)
    except BrokenPipeError:  # whoever reads stdout stopped ("avmc advise ... | head -c 80")
        # point stdout at /dev/null so the interpreter's final flush does not fail again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports a tool stopped by a closed pipe
    except OSError as err:
        if err.errno in MACHINE_ERRNOS:
            where = f" ({err.filename})" if err.filename else ""
            return _fail(f"{err.strerror}{where}", 1)
        raise


if __name__ == "__main__":
    sys.exit(main())
