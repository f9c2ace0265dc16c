"""Reliability II: no secret on stdout or disk in any form, bad answers and files named in one
line, damaged inputs refused (issue: Reliability II)."""

import contextlib
import json

import pytest

from avmc.cli import main
from avmc.errors import InputError
from avmc.evaluation.records import read_csv_rows, read_json, redact, to_json, write_json
from tests.test_llm import GOOD, TASK, ChatServer

QUOTED_KEY = 'sk-"q"\\b\\s-XYZ987'  # a key with a quote and backslashes


def _everything_written(root) -> str:
    return "\n".join(p.read_text(errors="ignore") for p in root.rglob("*") if p.is_file())


def test_a_key_with_quotes_is_redacted_in_escaped_json_too(monkeypatch, tmp_path):
    monkeypatch.setenv("OPENAI_API_KEY", QUOTED_KEY)
    record = {"error": f"401: incorrect API key {QUOTED_KEY}", QUOTED_KEY: [QUOTED_KEY]}
    text = to_json(record)
    escaped = json.dumps(QUOTED_KEY)[1:-1]
    assert QUOTED_KEY not in text and escaped not in text and "XYZ987" not in text
    write_json(tmp_path / "r.json", record)
    assert "XYZ987" not in (tmp_path / "r.json").read_text()
    assert redact(f"said {escaped}") == "said [redacted]"


def test_advise_json_explain_never_prints_an_echoed_key(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", QUOTED_KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    echo = {**GOOD, "rationale": f"your key is {QUOTED_KEY}"}
    server = ChatServer([(401, f"Incorrect API key provided: {QUOTED_KEY}"),
                         (200, json.dumps(echo)), (200, json.dumps(echo))])
    try:
        for extra in (["--json", "--explain"], []):
            main(["advise", "--task", TASK, "--llm", "openai", "--llm-base-url", server.url,
                  "--llm-model", "scripted", *extra])
            out = capsys.readouterr()
            for stream in (out.out, out.err):
                assert "XYZ987" not in stream
    finally:
        server.close()
    assert "XYZ987" not in _everything_written(tmp_path)


@pytest.mark.parametrize("key, message", [("abc", "too short"), ("sk-ключ-1234", "HTTP header")])
def test_a_key_that_cannot_be_sent_or_redacted_is_refused(monkeypatch, capsys, key, message):
    monkeypatch.setenv("OPENAI_API_KEY", key)
    assert main(["advise", "--task", TASK, "--llm", "openai"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("priorities", [{"safety": 1e999}, {"safety": "NaN"},
                                        {"x": 0.5}, {"safety": -0.2}])
def test_an_answer_with_non_finite_or_unknown_fields_is_not_a_guidance(priorities):
    from pydantic import ValidationError

    from avmc.llm.guidance import Guidance

    with pytest.raises(ValidationError):
        Guidance(**{**GOOD, "priorities": priorities})
    with pytest.raises(ValidationError):
        Guidance(**{**GOOD, "thresholds": {**GOOD["thresholds"], "force_n": float("inf")}})


def test_a_deeply_nested_file_is_one_line(tmp_path, capsys):
    path = tmp_path / "gains.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(Exception) as err:
        read_json(path, "gain file")
    assert "nested too deeply" in str(err.value)
    assert main(["eval", "--controller", str(path), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("seeds, message", [("0-100000", "more than 1000"),
                                            ("5-3", "runs backwards"),
                                            ("4294967296", "at most")])
def test_seed_lists_are_bounded_and_checked_before_any_folder(tmp_path, capsys, seeds, message):
    assert main(["train", "--seeds", seeds, "--steps", "10", "--out", str(tmp_path / "r")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_eval_neither_overwrites_nor_pools_silently(tmp_path, capsys):
    out = tmp_path / "e"
    assert main(["eval", "--episodes", "1", "--out", str(out)]) == 0
    before = (out / "metrics.json").read_text()
    assert main(["eval", "--episodes", "2", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "metrics.json").read_text() == before
    assert main(["eval", "--episodes", "2", "--out", str(out), "--overwrite"]) == 0
    assert json.loads((out / "metrics.json").read_text())["final_error_m"]["n"] == 2


def test_eval_of_a_run_with_an_unfinished_seed_says_what_it_pooled(tmp_path, capsys):
    from stable_baselines3 import PPO

    from avmc.envs.reach import ReachEnv
    from avmc.rl.config import build_config

    config = build_config({"env": {"configuration": "E"}, "normalize_observations": False,
                           "normalize_rewards": False})
    for seed in (0, 1):
        folder = tmp_path / "runs" / f"seed-{seed}"
        folder.mkdir(parents=True)
        write_json(folder / "config.json", config.model_dump(mode="json"))
    PPO("MlpPolicy", ReachEnv(configuration="E"), n_steps=64, batch_size=32,
        device="cpu").save(tmp_path / "runs" / "seed-0" / "model.zip")
    assert main(["eval", "--controller", str(tmp_path / "runs"), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 0
    err = capsys.readouterr().err
    assert "pooled 1 finished seed(s)" in err and "seed-1" in err
    described = json.loads((tmp_path / "e" / "metrics.json").read_text())["controllers"]
    assert any("seed-1" in note for note in described[0]["notes"])


@pytest.mark.slow
def test_a_damaged_latest_checkpoint_falls_back_to_the_one_before(tmp_path, capsys):
    from avmc.rl.config import build_config
    from avmc.rl.train import train_run

    settings = {"env": {"configuration": "E", "episode_steps": 100}, "total_steps": 2048,
                "rollout_steps": 256, "n_envs": 2, "checkpoint_every": 512, "eval_every": 10**9,
                "batch_size": 64, "n_epochs": 1}
    run = tmp_path / "run"
    train_run(run, build_config(settings))
    checkpoints = sorted((run / "checkpoints").glob("model_*.zip"),
                         key=lambda p: int(p.stem.split("_")[1]))
    latest = checkpoints[-1]
    latest.write_bytes(latest.read_bytes()[:100])  # a disk that filled up
    with (run / "curve.csv").open("a") as f:
        f.write("99,12")  # and a torn last line
    status = train_run(run, build_config({**settings, "total_steps": 3072}), resume=True)
    err = capsys.readouterr().err
    assert "cannot be loaded" in err and "resuming from the checkpoint at" in err
    assert status["state"] == "finished" and status["num_timesteps"] >= 3072
    rows = read_csv_rows(run / "curve.csv")
    episodes = [int(r["episode"]) for r in rows]
    assert episodes == list(range(episodes[0], episodes[0] + len(episodes)))  # no gap, no dup


def test_an_unfinished_study_job_made_with_other_settings_starts_again(tmp_path):
    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.study import EvalJob

    job = EvalJob("E", 1, baseline="hand-tuned")
    folder = tmp_path / "jobs" / job.id
    folder.mkdir(parents=True)
    write_json(folder / "job.json", {"id": job.id, "identity": "another", "spec": {
        **job.spec(), "episodes": 5}})
    (folder / "partial.txt").write_text("left by an interrupted run")
    messages = []
    summary = run_jobs([job], tmp_path, "inline", log=messages.append)
    assert summary.rerun == [job.id] and summary.done == [job.id]
    assert any("other settings" in m and "episodes" in m for m in messages)
    assert not (folder / "partial.txt").exists()


def test_two_studies_in_one_folder_are_refused(tmp_path):
    from avmc.evaluation.records import folder_lock
    from avmc.experiments.reproduce import reproduce
    from avmc.experiments.study import SCALES, Study

    with folder_lock(tmp_path / "study", "study folder"), pytest.raises(Exception) as err:
        reproduce(tmp_path / "study", Study(SCALES["smoke"]), "inline", 1)
    assert "in use" in str(err.value)


def test_traces_are_written_whole_before_the_metrics(tmp_path, monkeypatch):
    import numpy as np

    from avmc.envs.config import EnvConfig
    from avmc.evaluation.evaluate import evaluate
    from avmc.evaluation.fixed_gains import constant_policy

    result = evaluate(constant_policy(np.zeros(2)), EnvConfig(configuration="E"), 1, 0)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(OSError) as err:
        result.save(tmp_path / "e")
    assert "traces.npz" in str(err.value)
    assert not list((tmp_path / "e").iterdir())  # neither a partial file nor metrics.json


class RawServer:
    """Answers every POST with one fixed (content type, body), optionally a byte at a time."""

    def __init__(self, content_type: str, body: bytes, drip_s: float = 0.0):
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                self.rfile.read(int(self.headers.get("content-length", 0)))
                self.send_response(200)
                self.send_header("content-type", content_type)
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                try:
                    for i in range(len(body)):
                        self.wfile.write(body[i:i + 1])
                        self.wfile.flush()
                        if drip_s:
                            import time

                            time.sleep(drip_s)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02},
                         daemon=True).start()  # shutdown() waits for one poll

    def close(self):
        self.httpd.shutdown()


@pytest.mark.parametrize("content_type, body", [
    ("text/html", b"<html><body>502 Bad Gateway</body></html>"),
    ("application/json", b"<html><body>maintenance</body></html>"),
    ("application/json", b"[1, 2, 3]"),
    ("application/json", b'"just a string"')])
def test_an_answer_that_is_no_chat_completion_falls_back(monkeypatch, tmp_path, content_type,
                                                         body):
    from avmc.llm.advisors import OpenAIAdvisor
    from tests.test_llm import LIMITS

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    server = RawServer(content_type, body)
    try:
        advisor = OpenAIAdvisor(LIMITS, model="m", base_url=server.url,
                                cache_dir=tmp_path / "cache", attempts=2, log=lambda _: None)
        call = advisor.advise(TASK, None, 1)
    finally:
        server.close()
    assert call.fallback and call.errors and call.parsed() is not None


def test_the_deadline_bounds_a_server_that_drips_its_answer(monkeypatch, tmp_path):
    import time

    from avmc.llm.advisors import OpenAIAdvisor
    from tests.test_llm import LIMITS

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    answer = json.dumps({"id": "c", "object": "chat.completion", "created": 0, "model": "m",
                         "choices": [{"index": 0, "finish_reason": "stop", "message": {
                             "role": "assistant", "content": json.dumps(GOOD)}}]})
    server = RawServer("application/json", answer.encode(), drip_s=0.2)
    try:
        advisor = OpenAIAdvisor(LIMITS, model="m", base_url=server.url,
                                cache_dir=tmp_path / "cache", deadline_s=2.0, timeout_s=2.0,
                                log=lambda _: None)
        start = time.perf_counter()
        call = advisor.advise(TASK, None, 1)
        took = time.perf_counter() - start
    finally:
        server.close()
    assert took < 4.0 and call.fallback  # the late answer is not used
    assert any("deadline" in e for e in call.errors)


@pytest.mark.parametrize("entry", [{}, {"raw_answer": "not json at all"}, [1, 2], 5, ["x"],
                                   {"raw_answer": 5}, {"raw_answer": ["x"]},
                                   {"raw_answer": '{"labels":' * 5000 + "1" + "}" * 5000}])
def test_a_damaged_cache_entry_is_asked_again(monkeypatch, tmp_path, entry):
    from avmc.llm.advisors import OpenAIAdvisor, build_messages
    from tests.test_llm import LIMITS

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    server = ChatServer([(200, json.dumps(GOOD))])
    try:
        advisor = OpenAIAdvisor(LIMITS, model="scripted", base_url=server.url,
                                cache_dir=tmp_path / "cache", log=lambda _: None)
        key = advisor.cache_key(build_messages(TASK, None, 1, "guidance"))
        (tmp_path / "cache").mkdir()
        write_json(tmp_path / "cache" / f"{key}.json", entry)
        (tmp_path / "cache" / "servers.json").write_text('{"trunc')
        call = advisor.advise(TASK, None, 1)
    finally:
        server.close()
    assert not call.fallback and not call.cache_hit and len(server.requests) == 1
    assert isinstance(read_json(tmp_path / "cache" / "servers.json"), dict)


def test_a_password_in_the_base_url_reaches_no_record(monkeypatch, tmp_path):
    """``--llm-base-url http://user:pass@host/v1``: the request still goes there, and neither
    the cache (servers.json, the answer) nor the advisor's identity holds the password."""
    from avmc.llm.advisors import OpenAIAdvisor, public_url
    from tests.test_llm import LIMITS

    assert public_url("http://u:s3cret-pw@h:8/v1") == "http://[redacted]@h:8/v1"
    assert public_url("http://h:8/v1") == "http://h:8/v1" and public_url(None) is None
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-1234")
    server = ChatServer([(200, json.dumps(GOOD))])
    try:
        url = server.url.replace("http://", "http://reader:s3cret-pw@")
        advisor = OpenAIAdvisor(LIMITS, model="scripted", base_url=url,
                                cache_dir=tmp_path / "cache", log=lambda _: None)
        call = advisor.advise(TASK, None, 1)
    finally:
        server.close()
    assert not call.fallback and len(server.requests) == 1
    written = [p.read_text() for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert written and not any("s3cret-pw" in text for text in written)
    assert "s3cret-pw" not in json.dumps(advisor.describe())


@pytest.mark.parametrize("name, content, message", [
    ("b.toml", b"\xff\xfe\x00binary", "not text"),
    ("e.toml", b'env = "E"\n', "env must be a table"),
    ("d.yaml", b"seed: 1\nseed: 2\n", "twice"),
    ("n.yaml", b"[" * 5000 + b"]" * 5000, "not valid"),
    ("i.toml", b"seed = " + b"9" * 5000 + b"\n", "4300 digits"),
    ("i.yaml", b"seed: " + b"9" * 5000 + b"\n", "4300 digits")])
def test_a_bad_config_file_is_one_line(tmp_path, capsys, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    assert main(["train", "--config-file", str(path), "--steps", "10",
                 "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert main(["train", "--config-file", str(tmp_path), "--steps", "10",
                 "--out", str(tmp_path / "r")]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_a_huge_integer_in_a_gain_file_or_a_result_is_one_line(tmp_path, capsys):
    """More than 4300 digits: Python refuses to convert it (ValueError); the file is named in
    one line (read_json's InputError, on which a study discards a result.json and reruns)."""
    gains = tmp_path / "gains.json"
    gains.write_text('{"configuration": "E", "stiffness_n_per_m": [' + "9" * 5000 + "]}")
    assert main(["eval", "--controller", str(gains), "--nodes", "E", "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(gains) in err[0] and "4300 digits" in err[0], err
    result = tmp_path / "result.json"
    result.write_text('{"wall_s": ' + "1" * 5000 + "}")
    with pytest.raises(InputError, match="not valid JSON"):
        read_json(result, "job result")


def _a_run(folder):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from avmc.envs.reach import ReachEnv
    from avmc.rl.config import build_config

    folder.mkdir(parents=True)
    venv = VecNormalize(DummyVecEnv([lambda: ReachEnv(configuration="E")]))
    PPO("MlpPolicy", venv, n_steps=64, batch_size=32, device="cpu").save(folder / "model.zip")
    venv.save(folder / "vecnormalize.pkl")
    write_json(folder / "config.json",
               build_config({"env": {"configuration": "E"}}).model_dump(mode="json"))
    return folder


@pytest.mark.parametrize("damage, message", [
    ("config.json", None), ("model.zip", "cannot be loaded"),
    ("vecnormalize.pkl", "is not a VecNormalize")])
def test_a_broken_run_folder_is_one_line_or_evaluates(tmp_path, capsys, damage, message):
    run = _a_run(tmp_path / "run")
    if damage == "config.json":
        (run / damage).unlink()  # a bare model beside its normalisation: evaluated
    else:
        (run / damage).write_bytes((run / damage).read_bytes()[:50])
    status = main(["eval", "--controller", str(run), "--episodes", "1",
                   "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err
    if message is None:
        assert status == 0
    else:
        assert status == 2 and message in err and len(err.strip().splitlines()) == 1


def _children(pid: int) -> list[int]:
    from pathlib import Path

    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


@pytest.mark.slow
@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="/proc")
def test_pool_workers_die_with_a_killed_study(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    tests = Path(__file__).parent
    script = (f"import sys; sys.path.insert(0, {str(tests)!r})\n"
              "from jobs_for_tests import WaitJob\n"
              "from avmc.experiments.jobs import run_jobs\n"
              f"run_jobs([WaitJob('a', 120), WaitJob('b', 120)], {str(tmp_path)!r}, 'local', 2)\n")
    study = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 120
    while len(list(tmp_path.glob("jobs/wait/*/started"))) < 2:
        assert time.monotonic() < deadline and study.poll() is None
        time.sleep(0.5)
    workers = [p for p in _children(study.pid)
               if "multiprocessing" in Path(f"/proc/{p}/cmdline").read_text(errors="ignore")]
    assert len(workers) >= 2
    os.kill(study.pid, signal.SIGKILL)
    study.wait()
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{p}").exists() and "Z" not in
              Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
              for p in workers if Path(f"/proc/{p}").exists()):
        assert time.monotonic() < deadline, "a worker outlived the study"
        time.sleep(0.2)


def test_an_unreachable_ray_address_fails_in_seconds(tmp_path, capsys):
    import time

    start = time.perf_counter()
    assert main(["reproduce", "--scale", "smoke", "--executor", "ray", "--ray-address",
                 "127.0.0.1:1", "--out", str(tmp_path / "s")]) == 2
    assert time.perf_counter() - start < 15
    assert "no Ray cluster answers" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.slow(weight=6)
@pytest.mark.parametrize("reply", [None, b"HTTP/1.1 400 Bad Request\r\n\r\n"])
def test_an_open_port_that_is_not_ray_fails_in_seconds(tmp_path, capsys, reply):
    """A port that accepts but is no Ray head (silent, or another protocol): ray.init retried
    for minutes; the address is refused in one line in seconds, and no folder is made."""
    import socket
    import threading
    import time

    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = server.accept()
                if reply:
                    conn.recv(64)
                    conn.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    start = time.perf_counter()
    try:
        assert main(["reproduce", "--scale", "smoke", "--executor", "ray", "--ray-address",
                     f"127.0.0.1:{server.getsockname()[1]}", "--out", str(tmp_path / "s")]) == 2
    finally:
        server.close()
    assert time.perf_counter() - start < 15
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a Ray head" in err[0], err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv, message", [
    (["train", "--steps", "1000000000000"], "at most 1000000000"),
    (["advise", "--llm-base-url", "not-a-url"], "http(s) URL"),
    (["advise", "--task", "x" * 20_000], "at most 10000"),
    (["eval", "--controller", ""], "no controller named"),
])
def test_questionable_inputs_are_one_line(tmp_path, capsys, argv, message):
    argv = [*argv, "--out", str(tmp_path / "o")] if argv[0] != "advise" else argv
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_zero_width_network_is_refused(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("hidden_units = [0]\n")
    assert main(["train", "--config-file", str(config), "--out", str(tmp_path / "r")]) == 2
    assert "hidden_units" in capsys.readouterr().err


def test_a_run_is_not_trained_inside_a_run(tmp_path, capsys):
    run = tmp_path / "runs" / "seed-0"
    run.mkdir(parents=True)
    write_json(run / "config.json", {})
    assert main(["train", "--steps", "10", "--out", str(run / "more")]) == 2
    assert "--resume" in capsys.readouterr().err
    assert not (run / "more").exists()


def test_a_refused_refine_leaves_no_folder(tmp_path, capsys):
    fresh = tmp_path / "fresh"
    assert main(["refine", "--stages", "0", "--out", str(fresh)]) == 2
    assert "--stages" in capsys.readouterr().err and not fresh.exists()
    out = tmp_path / "refine"
    (out / "stage-1").mkdir(parents=True)  # an unrecorded refinement's: refused, kept
    assert main(["refine", "--steps", "6144", "--out", str(out)]) == 2
    assert (out / "stage-1").exists() and "unrecorded" in capsys.readouterr().err


def test_written_records_get_the_usual_file_mode(tmp_path):
    import os
    import stat

    path = write_json(tmp_path / "r.json", {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask


@pytest.mark.slow(weight=4)
def test_a_study_with_failed_jobs_says_so_in_its_report_and_exit_status(tmp_path, monkeypatch,
                                                                        capsys):
    from avmc.experiments import reproduce as reproduce_module
    from avmc.experiments.jobs import RunSummary, job_dir
    from avmc.experiments.report import write_report
    from avmc.experiments.study import SCALES, Study

    study = Study(SCALES["smoke"])
    failed = study.videos()[0].id
    write_json(job_dir(tmp_path, failed) / "error.json", {"id": failed, "error": "FatalError"})
    summary = RunSummary(failed=[failed], blocked=["eval/x"])
    report = write_report(tmp_path, study, summary, 1.0).read_text()
    assert report.splitlines()[2].startswith("**Incomplete: 1 jobs failed and 1 were blocked")

    def fake_reproduce(out, study, *args, **kwargs):
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "study.json", {"jobs": summary.__dict__})
        return (out / "REPORT.md")

    monkeypatch.setattr(reproduce_module, "reproduce", fake_reproduce)
    assert main(["reproduce", "--scale", "smoke", "--out", str(tmp_path / "s")]) == 1
    assert "1 jobs failed" in capsys.readouterr().err
