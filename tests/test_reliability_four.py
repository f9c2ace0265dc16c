"""Reliability IV: a key of any alphabet fully redacted, no code run from a model file, every
server answer shape falls back, and no count without a bound (issue: Reliability IV)."""

import base64
import contextlib
import gzip
import json
import pickle
import random
import threading
import time
import urllib.parse
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from avmc.cli import main
from avmc.evaluation.records import PREFIX_CHARS, redact, secret_problem
from tests.test_llm import GOOD, LIMITS, TASK

KEY = "sk-AbCdEfGhIjKlMnOp/QrStUvWxYz0123456789+abc="  # the issue's: "/", "+" and "="


def _windows(form: str, width: int = 10) -> list[str]:
    """Every stretch of ``width`` characters of ``form``: a tail left behind shows as one."""
    return [form[i:i + width] for i in range(max(len(form) - width + 1, 1))]


ENCODINGS = {
    "raw": lambda k: k, "json": lambda k: json.dumps(k)[1:-1], "repr": lambda k: repr(k)[1:-1],
    "repr-of-repr": lambda k: repr(repr(k)[1:-1])[1:-1],
    "json-in-json": lambda k: json.dumps(json.dumps(k)[1:-1])[1:-1],
    "url": lambda k: urllib.parse.quote(k, safe=""), "url-form": urllib.parse.quote_plus,
    "base64": lambda k: base64.b64encode(k.encode()).decode(),
    "base64-url": lambda k: base64.urlsafe_b64encode(k.encode()).decode().rstrip("="),
}


def _escaped(key: str) -> dict[str, str]:
    return {name: encode(key) for name, encode in ENCODINGS.items()}


def _leaked(text: str, key: str) -> list[str]:
    return [name for name, form in _escaped(key).items()
            if any(w in text for w in _windows(form))]


def _everything_written(root) -> str:
    return "\n".join(p.read_text(errors="ignore") for p in root.rglob("*") if p.is_file())


# ----------------------------------------------------------------------------- 1. any alphabet
def test_the_issues_key_leaves_no_tail():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OPENAI_API_KEY", KEY)
        assert redact(f"Incorrect API key provided: {KEY}.") == \
            "Incorrect API key provided: [redacted]."
        for name, encode in ENCODINGS.items():
            said = redact(f"the server said <{encode(KEY)}> and {encode(KEY[:-3])}")
            assert not _leaked(said, KEY), (name, said)


def test_keys_drawn_from_every_printable_ascii_character_are_redacted_whole(monkeypatch):
    rng = random.Random(7)
    alphabet = [chr(c) for c in range(33, 127)] + [" "]
    tried = 0
    while tried < 120:
        key = "".join(rng.choice(alphabet) for _ in range(rng.randint(8, 64))).strip()
        if secret_problem(key):
            continue
        tried += 1
        monkeypatch.setenv("OPENAI_API_KEY", key)
        for name, encode in ENCODINGS.items():
            cut = key[:PREFIX_CHARS + 2]  # a copy cut short, then encoded
            text = redact(f"a {encode(key)} b {encode(cut)} c")
            assert not _leaked(text, key) and text.count("[redacted]") == 2, (key, name, text)


class Server:
    """Answers every POST with what ``reply(request_headers)`` gives: (status, headers,
    body bytes); records each request's headers."""

    def __init__(self, reply):
        self.headers: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                self.rfile.read(int(self.headers.get("content-length", 0)))
                server.headers.append(dict(self.headers))
                status, headers, body = reply(dict(self.headers))
                self.send_response(status)
                for name, value in {"content-type": "application/json", **headers}.items():
                    self.send_header(name, value)
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/v1"
        # a short poll: shutdown() waits for it (0.5 s a server by default)
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02},
                         daemon=True).start()

    def close(self):
        self.httpd.shutdown()


def _completion(content) -> bytes:
    message = {"role": "assistant", "content": content}
    return json.dumps({"id": "c", "object": "chat.completion", "created": 0, "model": "m",
                       "choices": [{"index": 0, "message": message, "finish_reason": "stop"}]}
                      ).encode()


def _echo(headers) -> tuple[int, dict, bytes]:
    """A 401 that quotes what it was sent, as some proxies do."""
    said = headers.get("Authorization", "") or headers.get("authorization", "")
    body = json.dumps({"error": {"message": f"Incorrect API key provided: {said}; also "
                                            f"{said.split(' ')[-1][:20]}",
                                 "type": "invalid_request_error"}})
    return 401, {}, body.encode()


def test_a_server_echoing_the_issues_key_leaves_no_form_of_it_anywhere(monkeypatch, tmp_path,
                                                                        capsys):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    server = Server(_echo)
    try:
        assert main(["advise", "--llm", "openai", "--llm-base-url", server.url, "--task", TASK,
                     "--llm-model", "m", "--json", "--explain"]) == 0
    finally:
        server.close()
    out = capsys.readouterr()
    assert "[redacted]" in out.out
    for stream in (out.out, out.err, _everything_written(tmp_path)):
        assert not _leaked(stream, KEY)


# ----------------------------------------------------------------------------- 2. word keys
@pytest.mark.parametrize("key", ["null", "true", "0000", "EMPTY", "password", "12345678"])
def test_a_word_or_number_key_is_refused_and_rewrites_no_words(monkeypatch, tmp_path, capsys,
                                                                key):
    monkeypatch.setenv("OPENAI_API_KEY", key)
    assert main(["advise", "--llm", "openai", "--task", "reach"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "OPENAI_API_KEY" in err[0], err
    text = f"{key} tolerance for contact, code {key}"
    assert redact(text) == text  # never sent, so never redacted
    out = tmp_path / f"eval-{key}"
    argv = ["eval", "--nodes", "E", "--episodes", "1", "--out", str(out)]
    monkeypatch.setattr("sys.argv", ["avmc", *argv])  # what the manifest records
    assert main(argv) == 0
    command = json.loads((out / "metrics.json").read_text())["manifest"]["command"]
    assert f"eval-{key}" in " ".join(command) and "[redacted]" not in json.dumps(command)


def test_the_offline_explanation_keeps_the_users_words(monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "null")
    assert main(["advise", "--task", "null tolerance for contact, code 0000", "--explain"]) == 0
    assert "[redacted]" not in capsys.readouterr().out


# ----------------------------------------------------------------------------- 3. URL secrets
def test_credentials_in_the_base_url_are_secrets_and_basic_auth_is_said(monkeypatch, tmp_path,
                                                                        capsys):
    password = "pa55-W0rd-secret"
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    server = Server(_echo)
    url = f"http://alice:{password}@127.0.0.1:{server.port}/v1"
    try:
        assert main(["advise", "--llm", "openai", "--llm-base-url", url, "--task", TASK,
                     "--llm-model", "m", "--json", "--explain"]) == 0
    finally:
        server.close()
    sent = server.headers[0].get("Authorization", "")
    assert sent == "Basic " + base64.b64encode(f"alice:{password}".encode()).decode()
    out = capsys.readouterr()
    assert "HTTP Basic authentication" in out.err and "not with OPENAI_API_KEY" in out.err
    for stream in (out.out, out.err, _everything_written(tmp_path)):
        assert not _leaked(stream, password) and not _leaked(stream, f"alice:{password}")
    import os

    assert "OPENAI_BASE_URL" not in os.environ  # held for the command only


def test_a_weak_password_in_the_base_url_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    assert main(["advise", "--llm", "openai", "--llm-base-url",
                 "http://user:pass@127.0.0.1:9/v1", "--task", "reach"]) == 2
    err = capsys.readouterr().err
    assert "password in the base URL" in err and "pass@" not in err


# ----------------------------------------------------------------------------- 4. model files
class _Plant:
    """A pickle that, unpickled, creates the file it names."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _tiny_run(folder):
    from tests.test_reliability_two import _a_run

    return _a_run(folder)


def _with_field(model, key, value):
    with zipfile.ZipFile(model) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data[key] = {":type:": "<class 'x'>",
                 ":serialized:": base64.b64encode(pickle.dumps(value)).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(model, "w") as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)


@pytest.mark.parametrize("field", ["policy_class", "observation_space", "lr_schedule",
                                   "something_else"])
def test_a_model_file_with_code_in_a_field_runs_none_of_it(tmp_path, capsys, field):
    run = _tiny_run(tmp_path / "run")
    planted = tmp_path / "planted"
    _with_field(run / "model.zip", field, _Plant(planted))
    assert main(["eval", "--controller", str(run / "model.zip"), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert not planted.exists()
    assert len(err.strip().splitlines()) == 1 and field in err and "io.open" in err, err


def test_a_statistics_file_with_code_runs_none_of_it(tmp_path, capsys):
    run = _tiny_run(tmp_path / "run")
    planted = tmp_path / "planted"
    (run / "vecnormalize.pkl").write_bytes(pickle.dumps(_Plant(planted)))
    assert main(["eval", "--controller", str(run), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert not planted.exists() and "is not a VecNormalize" in err
    assert len(err.strip().splitlines()) == 1


def test_an_honest_model_and_its_statistics_load_as_sb3_loads_them(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from avmc.rl.unpickling import load_model, read_vec_normalize

    run = _tiny_run(tmp_path / "run")
    ours, theirs = load_model(PPO, run / "model.zip", device="cpu"), PPO.load(
        run / "model.zip", device="cpu")
    assert ours.observation_space == theirs.observation_space
    assert type(ours.policy) is type(theirs.policy)
    for a, b in zip(ours.policy.parameters(), theirs.policy.parameters(), strict=True):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
    with (run / "vecnormalize.pkl").open("rb") as f:
        plain = pickle.load(f)
    read = read_vec_normalize(run / "vecnormalize.pkl")
    assert isinstance(read, VecNormalize)
    assert np.array_equal(read.obs_rms.mean, plain.obs_rms.mean)


# ----------------------------------------------------------------------------- 5-8. answers
def _body(shape) -> bytes:
    message = {"role": "assistant", "content": json.dumps(GOOD)}
    base = {"id": "c", "object": "chat.completion", "created": 0, "model": "m"}
    choice = {"index": 0, "message": message, "finish_reason": "stop"}
    shapes = {
        "content 5": {**message, "content": 5}, "content list": {**message, "content": [GOOD]},
        "content object": {**message, "content": GOOD}, "content true": {**message,
                                                                         "content": True},
        "refusal object": {**message, "content": None, "refusal": {"why": "no"}},
    }
    if shape in shapes:
        return json.dumps({**base, "choices": [{**choice, "message": shapes[shape]}]}).encode()
    if shape == "nested":
        return b"[" * 100_000 + b"]" * 100_000
    choices = {"choices 5": 5, "choices abc": "abc", "choices [5]": [5],
               "message 5": [{**choice, "message": 5}],
               "message null": [{**choice, "message": None}],
               "message missing": [{"index": 0, "finish_reason": "stop"}]}[shape]
    return json.dumps({**base, "choices": choices}).encode()


SHAPES = ["content 5", "content list", "content object", "content true", "refusal object",
          "nested", "choices 5", "choices abc", "choices [5]", "message 5", "message null",
          "message missing"]


def _ask(monkeypatch, tmp_path, headers, body, **settings):
    """(the openai advisor's call of TASK against a server answering ``headers`` and
    ``body`` to every request, that server)."""
    from avmc.llm.advisors import OpenAIAdvisor

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    server = Server(lambda _: (200, headers, body))
    try:
        advisor = OpenAIAdvisor(LIMITS, model="m", base_url=server.url,
                                cache_dir=tmp_path / "cache", log=lambda _: None, **settings)
        return advisor.advise(TASK, None, 1), server
    finally:
        server.close()


@pytest.mark.parametrize("shape", SHAPES)
def test_every_answer_shape_falls_back_to_the_offline_advisor(monkeypatch, tmp_path, shape):
    call, _ = _ask(monkeypatch, tmp_path, {}, _body(shape), attempts=2)
    assert call.fallback and len(call.errors) == 2 and call.parsed() is not None, call.errors


def test_an_answer_shape_in_the_command_line_is_a_fallback_not_a_traceback(monkeypatch,
                                                                           tmp_path, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    server = Server(lambda _: (200, {}, _body("choices [5]")))
    try:
        assert main(["advise", "--llm", "openai", "--llm-base-url", server.url,
                     "--task", TASK]) == 0
    finally:
        server.close()
    err = capsys.readouterr().err
    assert "the offline advisor answers" in err and "Traceback" not in err


def test_a_gzip_bomb_is_refused_before_it_inflates(monkeypatch, tmp_path):
    bomb = gzip.compress(b"[" * (64 << 20), compresslevel=9)  # 64 MiB in ~65 kB
    start = time.perf_counter()
    call, server = _ask(monkeypatch, tmp_path, {"content-encoding": "gzip"}, bomb, attempts=2)
    assert time.perf_counter() - start < 10.0
    assert call.fallback and all("inflates to more than" in e for e in call.errors), call.errors
    assert len(server.headers) == 2  # one request an attempt: not retried as a network error


def test_a_gzipped_answer_is_read(monkeypatch, tmp_path):
    call, server = _ask(monkeypatch, tmp_path, {"content-encoding": "gzip"},
                        gzip.compress(_completion(json.dumps(GOOD))))
    assert not call.fallback and call.parsed().rationale == GOOD["rationale"]
    assert server.headers[0].get("Accept-Encoding") == "gzip, deflate"


def test_control_characters_of_a_rationale_are_escaped_on_the_terminal(monkeypatch, tmp_path,
                                                                       capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    evil = {**GOOD, "rationale": "ok\x1b[2J\x1b]0;owned\x07\rlabels: none\u202e"}
    server = Server(lambda _: (200, {}, _completion(json.dumps(evil))))
    try:
        assert main(["advise", "--llm", "openai", "--llm-base-url", server.url,
                     "--task", TASK]) == 0
    finally:
        server.close()
    out = capsys.readouterr().out
    assert not any(c in out for c in "\x1b\x07\r\u202e")
    assert "\\x1b[2J" in out and "\\x07" in out


def test_a_models_answer_cannot_claim_to_be_the_user():
    from avmc.llm.guidance import guidance_from_answer

    answer = {**GOOD, "priorities": {"safety": 1.0, "compliance": 1.0, "efficiency": 1.0},
              "priority_source": "user"}
    guidance, notes = guidance_from_answer(json.dumps(answer), LIMITS)
    assert guidance.priority_source == "llm"
    assert sum(guidance.priorities.values()) == pytest.approx(1.0)
    assert any("normalised" in n for n in notes) and any("'user'" in n for n in notes)


# ----------------------------------------------------------------------------- 9-10. input
@pytest.mark.parametrize("argv, message", [
    (["eval", "--episodes", "99999999999999999999999"], "at most 5000 episodes"),
    (["eval", "--episodes", "100000000"], "at most 5000 episodes"),
    (["refine", "--stages", "99999999999"], "at most 100 stages"),
    (["tune-baseline", "--trials", "100000000"], "at most 10000 trials"),
    (["train", "--jobs", "99999999999999999999"], "at most 1024 jobs"),
    (["reproduce", "--jobs", "100000"], "at most 1024 jobs"),
    (["certify", "--controller", "x", "--states", "10000000000"], "at most 1000000 states"),
    (["advise", "--task", "go \udcff fast"], "byte no UTF-8 text holds (0xff"),
    (["eval", "--task", "go \udcff fast"], "byte no UTF-8 text holds (0xff"),
    (["reproduce", "--executor", "local", "--ray-address", "127.0.0.1:1"],
     "--ray-address is for --executor ray"),
])
def test_an_unbounded_count_or_undecodable_text_is_one_line(tmp_path, capsys, argv, message):
    assert main([*argv, "--out", str(tmp_path / "o")] if argv[0] != "advise" else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()


def test_ray_address_alone_implies_the_ray_executor(tmp_path, capsys):
    pytest.importorskip("ray")
    assert main(["reproduce", "--ray-address", "127.0.0.1:1", "--out", str(tmp_path / "o")]) == 2
    assert "no Ray cluster answers at 127.0.0.1:1" in capsys.readouterr().err


def test_bytes_that_are_not_utf8_in_argv_are_one_line(tmp_path):
    import os
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "avmc", "advise", "--task",
                           os.fsdecode(b"go \xff fast")], capture_output=True, timeout=120)
    assert done.returncode == 2 and b"Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and b"0xff" in done.stderr


# ----------------------------------------------------------------------------- 11-13. runs
def _finished_run(tmp_path):
    from tests.test_reliability_three import _run_with_logs

    return _run_with_logs(tmp_path / "runs" / "seed-0")


@pytest.mark.parametrize("status", [
    {"state": "finished", "num_timesteps": 2048},
    {"state": "finished", "num_timesteps": -5, "checkpoint": 2048},
    {"state": "finished", "num_timesteps": 2048, "checkpoint": -1},
])
def test_a_finished_run_with_a_damaged_status_is_not_retrained_from_scratch(tmp_path, capsys,
                                                                            status):
    from avmc.evaluation.records import write_json

    run = _finished_run(tmp_path)
    write_json(run / "status.json", status)
    before = (run / "model.zip").read_bytes(), (run / "curve.csv").read_bytes()
    assert main(["train", "--resume", str(run), "--steps", "8192"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "status.json" in err[0], err
    assert ((run / "model.zip").read_bytes(), (run / "curve.csv").read_bytes()) == before


def test_the_eval_note_names_the_steps_of_the_model_it_evaluated(tmp_path, capsys):
    """An extension killed after its checkpoint at 6 144 steps leaves the finished 2 048-step
    model; pooled with a seed at 4 096, the note says so."""
    from avmc.evaluation.records import write_json
    from tests.test_reliability_three import _run_with_logs, _set_model_steps

    run = _finished_run(tmp_path)
    config = json.loads((run / "config.json").read_text())
    write_json(run / "config.json", {**config, "total_steps": 16384})
    write_json(run / "status.json", {"state": "interrupted", "num_timesteps": 6144,
                                     "checkpoint": 6144})
    other = _run_with_logs(tmp_path / "runs" / "seed-1")
    _set_model_steps(other / "model.zip", 4096)
    assert main(["eval", "--controller", str(tmp_path / "runs"), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 0
    err = capsys.readouterr().err
    assert "trained 2048 of the 16384 steps" in err and "6144" not in err
    assert "different budgets" in err and "seed-0 2048" in err and "seed-1 4096" in err


@pytest.mark.slow(weight=4)  # trains 1024 steps each
@pytest.mark.parametrize("file, content, message", [
    ("curve.csv", "a,b,c\n1,2,3\n", "curve.csv is not an avmc log"),
    ("evaluations.csv", "a,b\n1,2\n", "evaluations.csv is not an avmc log"),
    ("manifest.json", "[]", "manifest.json is not a record"),
])
def test_a_damaged_log_under_resume_is_one_line_naming_it(tmp_path, capsys, file, content,
                                                          message):
    import yaml

    from tests.test_reliability import FAST

    config = tmp_path / "fast.yaml"
    config.write_text(yaml.safe_dump({**FAST, "checkpoint_every": 512}))
    out = tmp_path / "run"
    assert main(["train", "--config-file", str(config), "--steps", "1024", "--out",
                 str(out)]) == 0
    (out / "seed-0" / file).write_text(content)
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--steps", "2048"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "\n".join(err), err


# ----------------------------------------------------------------------------- 15. minor
@pytest.mark.parametrize("content", [f"[{json.dumps(GOOD)}]", json.dumps(GOOD) * 2,
                                     f"Here it is: {json.dumps(GOOD)} hope it helps"])
def test_a_guidance_file_is_one_object_and_nothing_else(content):
    from avmc.llm.guidance import GuidanceError, guidance_from_file

    with pytest.raises(GuidanceError, match="not one JSON object|not one object"):
        guidance_from_file(content, LIMITS)
    assert guidance_from_file(json.dumps(GOOD), LIMITS)[0].rationale == GOOD["rationale"]


def test_a_guidance_file_says_which_thresholds_are_defaults_and_takes_a_bom():
    from avmc.llm.guidance import guidance_from_file

    guidance, notes = guidance_from_file("\ufeff" + json.dumps({**GOOD, "thresholds": {}}),
                                         LIMITS)
    assert guidance.thresholds.force_n == 20.0
    assert sum("not given: the default" in n for n in notes) == 4


def test_a_toml_file_with_a_byte_order_mark_is_read(tmp_path):
    from avmc.rl.config import read_overrides

    path = tmp_path / "c.toml"
    path.write_bytes("\ufeffseed = 3\n".encode())
    assert read_overrides(path) == {"seed": 3}


def test_actions_of_other_dtypes_and_a_step_after_an_abort():
    from avmc.envs.reach import ReachEnv

    env = ReachEnv(configuration="E")
    env.reset(seed=0)
    shape = env.action_space.shape
    for dtype in (np.float16, np.int64):
        assert not env.step(np.zeros(shape, dtype=dtype))[2]
    for bad in (np.zeros(shape, dtype=complex), np.array(["a"] * shape[0]),
                np.array([None] * shape[0])):
        with pytest.raises(ValueError, match="real numbers"):
            env.step(bad)
    *_, terminated, _, info = env.step(np.full(shape, np.nan))
    assert terminated and info["invalid_action"]
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(shape))
    env.reset(seed=1)
    assert not env.step(np.zeros(shape))[2]


# ----------------------------------------------------------------------------- 14. Ray head lost
@pytest.mark.slow(weight=20)
def test_a_ray_head_killed_mid_study_ends_in_seconds_with_what_finished(tmp_path):
    """The head of a cluster started by hand is killed while a job runs: run_jobs stops within
    seconds (not Ray's own 60 s, which ends the process), the running job lost, the next never
    started, and the summary says why; nothing is submitted to the dead cluster."""
    import os
    import shutil
    import signal
    import socket
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    ray = pytest.importorskip("ray")
    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.study import EvalJob

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sessions = tempfile.mkdtemp(prefix="ray")
    try:  # Ray's token authentication, as tests/test_ecosystem.py sets it up
        from ray._raylet import AuthenticationMode, get_authentication_mode
        token_auth = get_authentication_mode() == AuthenticationMode.TOKEN
    except ImportError:
        token_auth = False
    if token_auth:
        subprocess.run([str(Path(sys.executable).with_name("ray")), "get-auth-token",
                        "--generate"], capture_output=True, check=True, timeout=120)
    log = (tmp_path / "head.log").open("w")
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         f"--port={port}", "--num-cpus=1", "--include-dashboard=false",
         "--disable-usage-stats", f"--temp-dir={sessions}"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    lines: list[str] = []

    def kill_when_started(line):
        lines.append(line)
        if line.startswith("started"):
            threading.Timer(3.0, lambda: os.killpg(head.pid, signal.SIGKILL)).start()

    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in (tmp_path / "head.log").read_text():
            assert time.monotonic() < deadline and head.poll() is None
            time.sleep(1)
        jobs = [EvalJob("E", 3000, baseline="hand-tuned"),  # minutes: still running when lost
                EvalJob("6-E", 1, baseline="hand-tuned")]
        start = time.monotonic()
        summary = run_jobs(jobs, tmp_path / "study", "ray", 1, f"127.0.0.1:{port}",
                           log=kill_when_started)
        took = time.monotonic() - start
    finally:
        ray.shutdown()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGKILL)
        head.wait(timeout=60)
        log.close()
        shutil.rmtree(sessions, ignore_errors=True)
    assert took < 45, (took, lines)
    assert summary.lost and "stopped answering" in summary.lost
    assert summary.failed == [jobs[0].id] and summary.blocked == [jobs[1].id]
    assert sum(line.startswith("started") for line in lines) == 1  # none sent to a dead head
    assert any("rerun the same command" in line for line in lines)


@pytest.mark.slow(weight=4)  # the smoke study's report and figures
def test_a_study_whose_cluster_was_lost_reports_what_finished_and_how_to_resume(
        tmp_path, monkeypatch, capsys):
    from avmc.evaluation.records import write_json
    from avmc.experiments import reproduce as reproduce_module
    from avmc.experiments.jobs import RunSummary
    from avmc.experiments.report import write_report
    from avmc.experiments.study import SCALES, Study

    study = Study(SCALES["smoke"])
    lost = "the Ray cluster at 127.0.0.1:6379 stopped answering"
    running = study.videos()[0].id  # lost while it ran: no error.json of its own
    summary = RunSummary(done=[], failed=[running], blocked=["eval/x"], lost=lost)
    report = write_report(tmp_path, study, summary, 1.0).read_text()
    assert f"* failed `{running}`: {lost}" in report and "rerun the same command" in report

    def fake_reproduce(out, study, *args, **kwargs):
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "study.json", {"jobs": summary.__dict__})
        return out / "REPORT.md"

    monkeypatch.setattr(reproduce_module, "reproduce", fake_reproduce)
    assert main(["reproduce", "--scale", "smoke", "--out", str(tmp_path / "s")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and lost in err[0] and "to resume" in err[0], err
