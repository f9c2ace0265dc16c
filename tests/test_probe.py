"""A probe of the command line: classes of bad input (Reliability II), each answered with one
line on stderr and exit status 2, no traceback, no secret in any stream or file (in any form),
and no file left half-written."""

import json

import pytest

from avmc.cli import main

KEY = 'sk-"q"\\b\\s-PROBE4242'


def _with(path, content, argv):
    """Write ``content`` to ``path`` (its folder made), then the arguments."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return argv


def _files(root):
    return [p for p in root.rglob("*") if p.is_file()]


CASES = {
    "nested gain file": lambda d: _with(d / "g.json", "[" * 100_000 + "]" * 100_000, [
        "eval", "--controller", str(d / "g.json"), "--out", str(d / "o")]),
    "binary config": lambda d: _with(d / "c.toml", b"\xff\x00", [
        "train", "--config-file", str(d / "c.toml"), "--out", str(d / "o")]),
    "env as a string": lambda d: _with(d / "c.toml", 'env = "E"', [
        "train", "--config-file", str(d / "c.toml"), "--out", str(d / "o")]),
    "duplicate yaml": lambda d: _with(d / "c.yaml", "seed: 1\nseed: 2\n", [
        "train", "--config-file", str(d / "c.yaml"), "--out", str(d / "o")]),
    "config is a folder": lambda d: ["train", "--config-file", str(d), "--out", str(d / "o")],
    "seeds too many": lambda d: ["train", "--seeds", "0-100000", "--out", str(d / "o")],
    "seeds backwards": lambda d: ["train", "--seeds", "5-3", "--out", str(d / "o")],
    "seed too large": lambda d: ["train", "--seeds", "4294967296", "--out", str(d / "o")],
    "steps too many": lambda d: ["train", "--steps", "1000000000000", "--out", str(d / "o")],
    "unknown option": lambda d: ["eval", "--bogus", "--out", str(d / "o")],
    "unknown command option": lambda d: ["--bogus"],
    "empty controller": lambda d: ["eval", "--controller", "", "--out", str(d / "o")],
    "no such controller": lambda d: ["eval", "--controller", str(d / "nothing.json"),
                                     "--out", str(d / "o")],
    "bad url": lambda d: ["advise", "--llm-base-url", "not-a-url"],
    "huge task": lambda d: ["advise", "--task", "reach " * 5000],
    "unreachable ray": lambda d: ["reproduce", "--executor", "ray", "--ray-address",
                                  "127.0.0.1:1", "--out", str(d / "o")],
    "short key": lambda d: ["advise", "--llm", "openai", "--task", "reach"],
    "null gain": lambda d: _with(d / "g.json", '{"configuration": "E", "gains": {"Kp_E": null, '
                                               '"Kd_E": 40}}', [
        "eval", "--controller", str(d / "g.json"), "--nodes", "E", "--out", str(d / "o")]),
    "boolean gain": lambda d: _with(d / "g.json", '{"configuration": "E", "gains": {"Kp_E": '
                                                  'true, "Kd_E": 40}}', [
        "eval", "--controller", str(d / "g.json"), "--nodes", "E", "--out", str(d / "o")]),
    "dangling link out": lambda d: (d / "link").symlink_to(d / "nowhere" / "x") or [
        "eval", "--episodes", "1", "--out", str(d / "link")],
    "bad curve rows": lambda d: _with(d / "run" / "curve.csv", "episode,timesteps\nx,y\n", [
        "plot", "curves", str(d / "run"), "--out", str(d / "c.png")]),
    # Reliability III
    "yaml key no name": lambda d: _with(d / "c.yaml", "? [a, b]\n: 1\n", [
        "train", "--config-file", str(d / "c.yaml"), "--out", str(d / "o")]),
    "run config an array": lambda d: _with(d / "run" / "model.zip", b"PK", []) or _with(
        d / "run" / "config.json", "[]", ["eval", "--controller", str(d / "run"),
                                          "--out", str(d / "o")]),
    "run status of the wrong type": lambda d: _with(d / "run" / "config.json", _config(), []) or
        _with(d / "run" / "status.json", '{"state": "finished", "num_timesteps": "abc"}', [
            "train", "--resume", str(d / "run"), "--steps", "4096"]),
    "long tasks-file line": lambda d: _with(d / "t.txt", "reach " * 3000, [
        "advise", "--tasks-file", str(d / "t.txt")]),
    "huge integer gain": lambda d: _with(d / "g.json", '{"configuration": "E", "gains": {"Kp_E": '
                                                       + "9" * 5000 + ', "Kd_E": 40}}', [
        "eval", "--controller", str(d / "g.json"), "--out", str(d / "o")]),
    "curve log of another program": lambda d: _with(d / "run" / "config.json", _config(), []) or
        _with(d / "run" / "curve.csv", "a,b\n1,2\n", [
            "plot", "curves", str(d / "run"), "--out", str(d / "c.png")]),
}


def _config() -> str:
    from avmc.rl.config import build_config

    return json.dumps(build_config({"env": {"configuration": "E"}}).model_dump(mode="json"))


def _key_forms(key: str) -> list[str]:
    """The key as a leak may show it: raw, JSON-escaped, repr, URL-encoded, base64, and any
    prefix of 8 characters of each (a copy cut short)."""
    import base64
    import urllib.parse

    forms = [key, json.dumps(key)[1:-1], repr(key)[1:-1], urllib.parse.quote(key, safe=""),
             base64.b64encode(key.encode()).decode()]
    return [f[:8] for f in forms] + ["PROBE4242"]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_line_and_leaves_nothing_behind(case, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "abc" if case == "short key" else KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    argv = CASES[case](tmp_path)
    status = main(argv)
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("avmc: error: "), out.err
    assert "Traceback" not in out.err
    ours = [p for p in _files(tmp_path) if p.parent.name not in ("run",) and p.name not in (
        "g.json", "c.toml", "c.yaml", "t.txt")]  # what avmc wrote, not the case's input
    written = "\n".join(p.read_text(errors="ignore") for p in ours)
    for form in _key_forms(KEY):
        assert form not in out.out and form not in out.err and form not in written, form
    for path in ours:
        if path.suffix == ".json":
            json.loads(path.read_text())  # every JSON file written still parses
    assert not [p for p in _files(tmp_path) if ".tmp" in p.name or p.name.endswith(".partial")]


# ----------------------------------------------------------------------------- Reliability IV
def _model_with_code(d):
    """A run folder whose model.zip holds a pickled field that would create ``d/planted``."""
    from tests.test_reliability_four import _Plant, _tiny_run, _with_field

    run = _tiny_run(d / "run")
    _with_field(run / "model.zip", "policy_class", _Plant(d / "planted"))
    return run


FOUR = {
    "episodes unbounded": lambda d: ["eval", "--episodes", "9" * 30, "--out", str(d / "o")],
    "stages unbounded": lambda d: ["refine", "--stages", "9" * 30, "--out", str(d / "o")],
    "trials unbounded": lambda d: ["tune-baseline", "--trials", "100000000",
                                   "--out", str(d / "o")],
    "jobs unbounded": lambda d: ["train", "--jobs", "9" * 30, "--out", str(d / "o")],
    "undecodable task": lambda d: ["advise", "--task", "go \udcff fast"],
    "undecodable eval task": lambda d: ["eval", "--task", "go \udcff fast", "--out",
                                        str(d / "o")],
    "model file with code": lambda d: ["eval", "--controller", str(_model_with_code(d)),
                                       "--episodes", "1", "--out", str(d / "o")],
    "ray address alone": lambda d: ["reproduce", "--ray-address", "127.0.0.1:1",
                                    "--out", str(d / "o")],
    "ray address with local": lambda d: ["reproduce", "--executor", "local", "--ray-address",
                                         "127.0.0.1:1", "--out", str(d / "o")],
    "word key": lambda d: ["advise", "--llm", "openai", "--task", "reach"],
    "weak url password": lambda d: ["advise", "--llm", "openai", "--llm-base-url",
                                    "http://u:pass@127.0.0.1:9/v1", "--task", "reach"],
    "toml with a bom and a bad value": lambda d: _with(d / "c.toml", "\ufeffbogus = 1\n", [
        "train", "--config-file", str(d / "c.toml"), "--out", str(d / "o")]),
}


@pytest.mark.parametrize("case", FOUR)
def test_reliability_four_input_is_one_line_and_runs_nothing(case, tmp_path, monkeypatch,
                                                             capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "null" if case == "word key" else KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    argv = FOUR[case](tmp_path)
    capsys.readouterr()
    status = main(argv)
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("avmc: error: "), out.err
    assert not (tmp_path / "planted").exists() and not (tmp_path / "o").exists()
    for form in _key_forms(KEY):
        assert form not in out.out and form not in out.err, form


@pytest.mark.slow(weight=4)
@pytest.mark.parametrize("seed", range(6))
def test_keys_of_every_printable_character_never_reach_a_stream_or_file(seed, tmp_path,
                                                                        monkeypatch, capsys):
    """A key drawn from every printable ASCII character, echoed whole and cut by the server in
    every form: gone from stdout, stderr and every file."""
    import random

    from avmc.evaluation.records import secret_problem
    from tests.test_reliability_four import ENCODINGS, Server, _everything_written, _leaked

    rng = random.Random(seed)
    key = ""
    while not key or secret_problem(key):
        key = "".join(rng.choice([chr(c) for c in range(32, 127)])
                      for _ in range(rng.randint(12, 60))).strip()
    said = " | ".join(encode(key) + " / " + encode(key[:10]) for encode in ENCODINGS.values())
    body = json.dumps({"error": {"message": f"bad key {said}", "type": "x"}}).encode()
    server = Server(lambda _: (401, {}, body))
    monkeypatch.setenv("OPENAI_API_KEY", key)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    try:
        assert main(["advise", "--llm", "openai", "--llm-base-url", server.url, "--task",
                     "reach the target", "--json", "--explain"]) == 0
    finally:
        server.close()
    out = capsys.readouterr()
    for stream in (out.out, out.err, _everything_written(tmp_path)):
        assert not _leaked(stream, key), (key, stream[:400])


@pytest.mark.slow(weight=4)
def test_every_answer_shape_is_the_offline_fallback_on_the_command_line(tmp_path, monkeypatch,
                                                                       capsys):
    from tests.test_reliability_four import SHAPES, Server, _body

    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    for shape in SHAPES:
        monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / shape / "cache"))
        server = Server(lambda _, s=shape: (200, {}, _body(s)))
        try:
            status = main(["advise", "--llm", "openai", "--llm-base-url", server.url,
                           "--task", "reach the target", "--json"])
        finally:
            server.close()
        out = capsys.readouterr()
        assert status == 0 and "Traceback" not in out.err, (shape, out.err)
        assert "the offline advisor answers" in out.err, shape
        json.loads(out.out)  # the fallback's Guidance
