"""Reliability III: redaction that cannot be cut or re-encoded around, no file clobbered or
destroyed, every damaged input one line (issue: Reliability III)."""

import base64
import json
import urllib.parse

import pytest

from avmc.cli import main
from avmc.evaluation.records import PREFIX_CHARS, clip, redact
from tests.test_llm import GOOD, TASK, ChatServer

LONG_KEY = "sk-proj-" + "".join(chr(ord("a") + i % 26) + str(i % 10) for i in range(46))
SLASHED_KEY = "sk-\\\\\\a\\b-" + "Q7" * 10  # backslashes that repr would double


def _forms(key: str) -> dict[str, str]:
    raw = key.encode()
    return {"raw": key, "json": json.dumps(key)[1:-1], "repr": repr(key)[1:-1],
            "url": urllib.parse.quote(key, safe=""), "url-form": urllib.parse.quote_plus(key),
            "base64": base64.b64encode(raw).decode(),
            "base64-url": base64.urlsafe_b64encode(raw).decode().rstrip("=")}


def _leaks(text: str, key: str) -> list[str]:
    """The forms of ``key`` of which a PREFIX_CHARS-character prefix is in ``text``."""
    return [name for name, form in _forms(key).items() if form[:PREFIX_CHARS] in text]


def _everything_written(root) -> str:
    return "\n".join(p.read_text(errors="ignore") for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize("key", [LONG_KEY, SLASHED_KEY])
def test_every_form_of_the_key_and_every_cut_copy_is_redacted(monkeypatch, key):
    monkeypatch.setenv("OPENAI_API_KEY", key)
    for name, form in _forms(key).items():
        said = f"the server said <{form}> twice: {form}!"
        assert redact(said) == "the server said <[redacted]> twice: [redacted]!", name
        for cut in (PREFIX_CHARS, PREFIX_CHARS + 3, len(form) - 1):
            assert redact(f"..{form[:cut]}") == "..[redacted]", (name, cut)
    assert redact(f"a {key[:PREFIX_CHARS - 1]} b") == f"a {key[:PREFIX_CHARS - 1]} b"
    error = "e" * 150 + key  # a cut at 200 falls inside the key: clip redacts before it cuts
    assert not _leaks(clip(error, 200), key) and not _leaks(redact(error[:200]), key)
    assert not _leaks(repr(clip(f"answer {key}", 80)), key)


def test_a_key_cut_or_reencoded_by_the_server_reaches_no_stream_or_file(monkeypatch, tmp_path,
                                                                        capsys):
    monkeypatch.setenv("OPENAI_API_KEY", LONG_KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    forms = _forms(LONG_KEY)
    echo = {**GOOD, "rationale": " ".join(f"{name}={form}" for name, form in forms.items())}
    server = ChatServer([(400, "x" * 150 + LONG_KEY)] * 5
                        + [(200, f"no JSON here, only {SLASHED_KEY} and {LONG_KEY}"),
                           (200, json.dumps(echo))])
    try:
        main(["advise", "--task", TASK, "--llm", "openai", "--llm-base-url", server.url,
              "--llm-model", "scripted", "--json", "--explain"])
    finally:
        server.close()
    out = capsys.readouterr()
    assert "[redacted]" in out.out  # the echoed rationale got through, redacted
    for stream in (out.out, out.err, _everything_written(tmp_path)):
        assert not _leaks(stream, LONG_KEY)


@pytest.mark.parametrize("argv", [
    ["eval", "--controller", "hand-tuned", "--nodes", "E", "--episodes", "1"],
    ["sweep", "--reading", "literal", "--episodes", "1"],
])
def test_two_commands_writing_one_folder_at_once_are_refused(tmp_path, capsys, argv):
    """While another avmc command holds the output folder, a second one is refused in one
    line and writes nothing there."""
    from avmc.evaluation.records import folder_lock

    out = tmp_path / "out"
    with folder_lock(out, "evaluation folder"):
        assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "in use by avmc process" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == [".lock"]
    assert main([*argv, "--out", str(out)]) == 0  # once it is free, the command runs
