"""What run folders are made of, read and written in one place.

* JSON: strict (a non-finite number is written as ``null``, never as the literal ``NaN`` that
  other JSON readers reject), written atomically (a kill never leaves half a file), with every
  secret the process knows (the API key in ``OPENAI_API_KEY``) replaced by ``[redacted]``; a
  file that cannot be read is named in the error.
* CSV logs (learning curves, evaluations during training): appended row by row, rewritten
  atomically.
* Output folders and files are checked before the work that fills them starts.
"""

from __future__ import annotations

import base64
import csv
import errno
import fcntl
import functools
import io
import json
import math
import os
import stat
import tempfile
import unicodedata
import urllib.parse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from avmc.errors import MACHINE_ERRNOS, InputError

__all__ = [
    "CURVE_FIELDS",
    "CsvLog",
    "clip",
    "differences",
    "escape_controls",
    "folder_lock",
    "prepare_output_dir",
    "prepare_output_file",
    "read_csv_rows",
    "read_json",
    "read_learning_curve",
    "read_numeric_csv",
    "read_record",
    "redact",
    "secret_problem",
    "to_json",
    "url_credentials",
    "url_secrets_known",
    "write_atomically",
    "write_csv_rows",
    "write_json",
    "write_text",
]

SECRET_ENV_VARS = ("OPENAI_API_KEY",)
URL_ENV_VARS = ("OPENAI_BASE_URL",)  # the credentials of a base URL are secrets too
REDACTED = "[redacted]"
# One row per finished training episode (curve.csv of a training run).
CURVE_FIELDS = ("episode", "timesteps", "return", "final_error_m", "reach_time_s",
                "peak_force_n", "lyapunov_multiplier", "decrease_rate_batch")


# ----------------------------------------------------------------------------- secrets
PREFIX_CHARS = 8  # a cut copy of a secret this long or longer is redacted too
MIN_SECRET_CHARS = 8  # a shorter secret could not be told apart from ordinary words


def secret_problem(value: str) -> str | None:
    """Why ``value`` cannot be a secret avmc sends and keeps out of what it writes, or None:
    at least MIN_SECRET_CHARS printable ASCII characters (an HTTP header), no space at either
    end, and of two kinds at least (letters, digits, signs): a word or a number such as
    ``null``, ``EMPTY`` or ``0000`` would be redacted out of the user's own words."""
    if len(value) < MIN_SECRET_CHARS:
        return (f"is {len(value)} character(s) long: too short to be kept out of the files "
                f"written; use at least {MIN_SECRET_CHARS}")
    if not (value.isascii() and value.isprintable()):
        return "holds characters an HTTP header cannot carry (non-ASCII or control characters)"
    if value != value.strip():
        return "begins or ends with a space, which an HTTP header cannot carry: remove it"
    kinds = {"letter" if c.isalpha() else "digit" if c.isdigit() else "sign" for c in value}
    if len(kinds) < 2:
        return ("is a plain word or number: it could not be told apart from the words and "
                "numbers in what is written; a key mixes letters with digits or signs")
    return None


def url_credentials(url: str | None) -> tuple[str, str] | None:
    """(user, password) that ``url`` carries (``http://user:pass@host/v1``), percent-decoded,
    or None."""
    if not url or "@" not in url:
        return None
    try:
        parts = urllib.parse.urlsplit(url)
    except ValueError:
        return None
    if "@" not in parts.netloc:
        return None
    user, _, password = parts.netloc.rsplit("@", 1)[0].partition(":")
    return urllib.parse.unquote(user), urllib.parse.unquote(password)


@contextmanager
def url_secrets_known(url: str | None) -> Iterator[None]:
    """``url``, where it carries credentials, held in OPENAI_BASE_URL while the block runs:
    where :func:`redact` (and every process started meanwhile) reads the secrets it keeps
    out of what is written."""
    if url_credentials(url) is None or os.environ.get(URL_ENV_VARS[0]) == url:
        yield
        return
    before = os.environ.get(URL_ENV_VARS[0])
    os.environ[URL_ENV_VARS[0]] = url
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(URL_ENV_VARS[0], None)
        else:
            os.environ[URL_ENV_VARS[0]] = before


def _secrets() -> list[str]:
    """What avmc can send and must never write: the API key, and the password of a base URL
    (with its user), from the environment; a value :func:`secret_problem` refuses is never
    sent (refused at the door), so never redacted."""
    found = [v for name in SECRET_ENV_VARS
             if (v := os.environ.get(name, "")) and secret_problem(v) is None]
    for name in URL_ENV_VARS:
        if (creds := url_credentials(os.environ.get(name))) and not secret_problem(creds[1]):
            found += [creds[1], f"{creds[0]}:{creds[1]}"]
    return found


def _escapes(secret: str) -> set[str]:
    """``secret`` itself and as an escape writes it: inside a JSON string (with and without
    ASCII escapes), as Python's repr quotes it (either quote), URL-encoded (path and form)."""
    doubled = secret.replace("\\", "\\\\")
    return {secret, json.dumps(secret)[1:-1], json.dumps(secret, ensure_ascii=False)[1:-1],
            repr(secret)[1:-1], doubled, doubled.replace("'", "\\'"),
            doubled.replace('"', '\\"'), urllib.parse.quote(secret, safe=""),
            urllib.parse.quote_plus(secret)}


@functools.lru_cache(maxsize=8)
def _forms(secret: str) -> tuple[str, ...]:
    """A secret as it may appear in text: every escape of it (:func:`_escapes`) and every
    escape of those (a JSON string quoted inside another, a repr of a repr), and in base64
    (standard and URL-safe, with and without padding: an HTTP Basic header)."""
    raw = secret.encode()
    b64 = [base64.b64encode(raw).decode(), base64.urlsafe_b64encode(raw).decode()]
    forms = {f for once in _escapes(secret) for f in _escapes(once)}
    return tuple(sorted(forms | {*b64, *(b.rstrip("=") for b in b64)}, key=len, reverse=True))


def _spans(text: str, form: str) -> Iterator[tuple[int, int]]:
    """(start, end) of every copy of ``form`` in ``text``, and of every prefix of it of
    PREFIX_CHARS or more characters (a copy cut short)."""
    head = form[:PREFIX_CHARS]
    at = 0
    while (found := text.find(head, at)) >= 0:
        end = found + len(head)
        while end - found < len(form) and end < len(text) and text[end] == form[end - found]:
            end += 1
        yield found, end
        at = found + 1


def redact(text: str) -> str:
    """``text`` with every known secret, in every form it may take (:func:`_forms`) and cut
    to any prefix of PREFIX_CHARS or more characters, replaced by ``[redacted]``: the union
    of every form's copies, so that forms sharing a head (a key and its URL-encoding, up to
    its first ``/``) cannot hide each other's tails. Redact before truncating or quoting: a
    cut or an escape made first can hide a copy."""
    spans = sorted(span for secret in _secrets() for form in _forms(secret)
                   for span in _spans(text, form))
    if not spans:
        return text
    pieces, at = [], 0
    for start, end in spans:
        if start > at:
            pieces += [text[at:start], REDACTED]
        elif not pieces:
            pieces.append(REDACTED)
        at = max(at, end)
    return "".join(pieces) + text[at:]


def clip(text: str, chars: int) -> str:
    """At most ``chars`` characters of ``text``, redacted first (what an error or a note may
    quote of an answer or a server's message)."""
    return redact(text)[:chars]


def escape_controls(text: str, keep: str = "\n") -> str:
    """``text`` with every control or format character (an escape sequence's ESC, a bell, a
    carriage return, a bidirectional override) but those in ``keep`` written as a Python
    escape (``\\x1b``): what a terminal shows of text a model or a file wrote."""
    return "".join(c if c in keep or unicodedata.category(c) not in ("Cc", "Cf", "Zl", "Zp")
                   else repr(c)[1:-1] for c in text)


# ----------------------------------------------------------------------------- JSON
def _plain(value: Any, text: Callable[[str], str] = str) -> Any:
    """A copy with NaN/inf floats as None, numpy scalars/arrays as Python values and ``text``
    applied to every string, keys too (:func:`redact`: secrets gone before encoding, where an
    escape could hide them from a redaction of the encoded text)."""
    if isinstance(value, dict):
        return {text(str(k)): _plain(v, text) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v, text) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), text)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, str):
        return text(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def to_json(record: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``record`` (non-finite numbers as null), secrets redacted from its
    strings and keys (never from the encoded text: a short key such as ``true`` or ``0000``
    would replace a literal or a number and leave invalid JSON)."""
    record = _plain(record, redact if _secrets() else str)
    return json.dumps(record, indent=indent, allow_nan=False)


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` atomically (temporary file, then rename), secrets redacted."""
    return _replace_file(path, redact(text))


def _replace_file(path: Path, text: str) -> Path:
    return write_atomically(path, lambda tmp: tmp.write_text(text))


def write_atomically(path: Path, write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` to a temporary file beside ``path`` (same suffix: SB3 appends ``.zip`` to
    a path without one; the mode open() would give), then rename it over ``path``: a write
    that fails (a full disk, a file size limit, a kill) leaves the file that was there whole.
    Every file avmc rewrites goes through here; a write the system refuses (a full disk, a
    file size limit, no permission) is an InputError naming ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                    suffix=f".tmp{path.suffix}")
    except OSError as err:
        _refuse_write(path, err)
    tmp = Path(name)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # what open() would give, not mkstemp's 0600
        os.close(fd)
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        _refuse_write(path, err)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _refuse_write(path: Path, err: OSError) -> NoReturn:
    """One rule for a write that fails: the machine's refusal (a full disk, a size limit, no
    permission) an OSError (exit 1), anything else (a file where a folder should be) an
    InputError (exit 2); either names ``path``."""
    message = f"cannot write {path}: {_reason(err)}"
    if err.errno in MACHINE_ERRNOS:
        raise OSError(err.errno, message) from None
    raise InputError(message) from None


def _reason(err: OSError) -> str:
    if err.errno == errno.ENOSPC:
        return "no space left on the device"
    if err.errno == errno.EFBIG:
        return "the file size limit is reached"
    return err.strerror or type(err).__name__


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: Path, record: Any) -> Path:
    """Write ``record`` as strict JSON, atomically, secrets redacted (:func:`to_json`)."""
    return _replace_file(path, to_json(record) + "\n")


def read_json(path: Path, what: str = "file") -> Any:
    """The JSON in ``path``; InputError naming the file if it is missing or not valid JSON."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{what} {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{what} {path} cannot be read: {err}") from None
    try:
        return json.loads(text)
    except ValueError as err:  # JSONDecodeError, or an integer of more than 4300 digits
        reason = str(err).split(";")[0]
        raise InputError(f"{what} {path} is not valid JSON: {reason}") from None
    except RecursionError:
        raise InputError(f"{what} {path} is nested too deeply to be a record") from None


_JSON_TYPES = {dict: "an object", list: "an array", str: "a string", bool: "true or false",
               int: "an integer", float: "a number", type(None): "null"}


def _json_type(value: Any) -> str:
    return _JSON_TYPES.get(type(value), type(value).__name__)


def read_record(path: Path, what: str = "file", required: dict[str, type] | None = None,
                typed: dict[str, type] | None = None) -> dict:
    """:func:`read_json` of a file that must hold a JSON object: each field of ``required``
    present with its type, each of ``typed`` of its type or null where present (an ``int``
    field is no ``true`` and no ``1.5``); InputError naming the file and the field otherwise."""
    record = read_json(path, what)
    if not isinstance(record, dict):
        raise InputError(f"{what} {path} is not a record: it holds {_json_type(record)}, not "
                         f"an object")
    for name, kind in {**(typed or {}), **(required or {})}.items():
        if name not in record or (record[name] is None and name not in (required or {})):
            if name in (required or {}):
                raise InputError(f"{what} {path} has no {name!r}")
            continue
        value, kinds = record[name], (int, float) if kind is float else kind  # JSON numbers
        if not isinstance(value, kinds) or (isinstance(value, bool) and kind is not bool):
            raise InputError(f"{what} {path}: {name!r} must be {_JSON_TYPES.get(kind, kind)}, "
                             f"got {clip(repr(value), 60)}")
    return record


def differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``key old -> new`` for every (nested, dotted) key whose value differs."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key} {a!r} -> {b!r}")
    return out


# ----------------------------------------------------------------------------- CSV
def read_csv_rows(path: Path, fields: tuple[str, ...] | None = None) -> list[dict[str, str]]:
    """The complete rows of a CSV file with a header; [] if it does not exist. A last line
    without its newline (a process killed while writing it) and rows with too few or too many
    fields are left out. ``fields``: the header it must start with (InputError naming the file
    otherwise)."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(errors="replace")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = csv.DictReader(io.StringIO(text, newline=""))
    if fields is not None and text and tuple(rows.fieldnames or ())[:len(fields)] != fields:
        raise InputError(f"{path} is not an avmc log: its header is "
                         f"{clip(','.join(rows.fieldnames or ()), 80)!r}, expected "
                         f"{','.join(fields[:3])},...")
    return [r for r in rows if None not in r and all(v is not None for v in r.values())]


def read_numeric_csv(path: Path, fields: tuple[str, ...] | None = None
                     ) -> dict[str, np.ndarray] | None:
    """The columns of a CSV log as float arrays (an empty field is NaN); None if it has no
    row. A row that is not all finite numbers (a torn or foreign line) is left out."""
    columns: dict[str, list[float]] = {}
    for row in read_csv_rows(path, fields):
        try:
            values = {k: float(v) if v != "" else math.nan for k, v in row.items()}
        except (TypeError, ValueError):
            continue
        if any(math.isinf(v) for v in values.values()):
            continue
        for k, v in values.items():
            columns.setdefault(k, []).append(v)
    if not columns:
        return None
    return {k: np.array(v) for k, v in columns.items()}


def write_csv_rows(path: Path, fields, rows: list[dict]) -> None:
    """Rewrite a CSV file atomically."""

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    write_atomically(path, write)


class CsvLog:
    """A CSV file that grows by one row at a time (created with its header if missing)."""

    def __init__(self, path: Path, fields) -> None:
        self.path, self.fields = Path(path), tuple(fields)
        if not self.path.exists():
            write_csv_rows(self.path, self.fields, [])
        else:
            self._drop_torn_row()

    def _drop_torn_row(self) -> None:
        """A process killed mid-write leaves a last line without its newline: cut it, so that
        the rows appended next start on a line of their own."""
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            with self.path.open("r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)

    def append(self, row: dict) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)


def read_learning_curve(folder: Path) -> dict[str, np.ndarray] | None:
    """The columns of ``folder/curve.csv`` as float arrays; None if it has no row yet."""
    return read_numeric_csv(Path(folder) / "curve.csv", CURVE_FIELDS[:2])


# ----------------------------------------------------------------------------- outputs
def _check_writable(folder: Path, what: str) -> None:
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".avmc-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise InputError(f"{what} {folder} is not writable: {_reason(err)}") from None


def prepare_output_dir(path: Path, what: str = "output folder") -> Path:
    """Create ``path`` (and parents) and check it can be written, before any work starts."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise InputError(f"{what} {path} is a link to {os.readlink(path)}, which does not exist")
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} {path} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create {what} {path}: {err.strerror}") from None
    _check_writable(path, what)
    return path


def prepare_output_file(path: Path, suffixes: tuple[str, ...] = (),
                        what: str = "output file") -> Path:
    """Check that ``path`` can be written (its folder exists or can be made, it is not a
    folder, its suffix is one of ``suffixes``), before any work starts."""
    path = Path(path)
    if suffixes and path.suffix not in suffixes:
        listed = ", ".join(suffixes[:-1]) + (f" or {suffixes[-1]}" if len(suffixes) > 1
                                               else suffixes[-1])
        raise InputError(f"{what} must end in {listed}, got {str(path)!r}")
    if path.is_dir():
        raise InputError(f"{what} {path} is a folder")
    prepare_output_dir(path.parent, f"the folder of {what}")
    return path


@contextmanager
def folder_lock(folder: Path, what: str = "folder", create: bool = True) -> Iterator[None]:
    """Hold ``folder/.lock`` exclusively while the block runs; InputError at once if another
    process holds it. The lock goes with the process (a killed run leaves none behind).
    ``create=False``: only check, if the folder exists, that nobody holds it."""
    folder = Path(folder)
    if not create and not (folder / ".lock").exists():
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".lock"
    try:  # never through a symbolic link: the lock would truncate and write its target
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as err:
        if err.errno != errno.ELOOP:
            raise
        raise InputError(f"{lock} is a symbolic link, not {what} lock: remove it") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise InputError(f"{lock} is not a regular file, not {what} lock: remove it")
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="ignore").strip() or "another process"
            raise InputError(f"{what} {folder} is in use by {holder}; wait for it or use "
                             f"another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"avmc process {os.getpid()}".encode(), 0)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
