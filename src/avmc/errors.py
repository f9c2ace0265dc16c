"""The one exception type for problems with what a user asked for.

Library code raises :class:`InputError` where a config value, a file, a name or a folder given
by the user is invalid; the CLI prints it as one line and exits with status 2. Every other
exception is a bug or a fault of the machine and keeps its traceback.
"""

from __future__ import annotations

from pydantic import ValidationError

__all__ = ["InputError", "validation_message"]


class InputError(ValueError):
    """Invalid user input (a config value, a file, a name, an output folder): one line, exit 2."""


def validation_message(err: ValidationError, what: str) -> str:
    """One line naming every offending key of a pydantic validation error."""
    problems = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or what
        message = ("unknown key" if e["type"] == "extra_forbidden"
                   else e["msg"].removeprefix("Value error, "))
        problems.append(f"{key}: {message}")
    return f"invalid {what}: " + "; ".join(problems)
