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


def _set_model_steps(path, steps):
    """The model file ``path`` as if trained for ``steps`` (its data's num_timesteps)."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    members["data"] = json.dumps({**data, "num_timesteps": steps}).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)


def _run_with_logs(folder):
    """A tiny run folder (tests/test_reliability_two.py's) with a status and both logs."""
    from avmc.evaluation.records import CURVE_FIELDS, write_csv_rows, write_json
    from tests.test_reliability_two import _a_run

    run = _a_run(folder)
    _set_model_steps(run / "model.zip", 2048)
    config = json.loads((run / "config.json").read_text())
    write_json(run / "config.json", {**config, "total_steps": 2048})  # what the status says
    write_json(run / "status.json", {"state": "finished", "num_timesteps": 2048,
                                     "checkpoint": 2048})
    write_csv_rows(run / "curve.csv", CURVE_FIELDS,
                   [dict.fromkeys(CURVE_FIELDS, 1.0) | {"timesteps": t} for t in (600, 1200)])
    write_csv_rows(run / "updates.csv", ("timesteps", "Kp_E_mean", "policy_std"),
                   [{"timesteps": 2048, "Kp_E_mean": 200.0, "policy_std": 0.1}])
    return run


@pytest.mark.parametrize("file, content, command, message", [
    ("config.json", "[]", "eval", "config.json is not a record: it holds an array"),
    ("config.json", '{"env": 5}', "eval", "'env' must be an object, got 5"),
    ("config.json", '{"env": {"configuration": "E", "episode_steps": "x"}}', "eval",
     "config.json"),
    ("config.json", "[]", "actions", "config.json is not a record"),
    ("config.json", '{"algo": "ppo", "env": {}}', "actions", "names no node configuration"),
    ("status.json", "{}", "resume", "status.json has no 'state'"),
    ("status.json", "[]", "resume", "status.json is not a record"),
    ("status.json", '{"state": "finished", "num_timesteps": "abc"}', "resume",
     "'num_timesteps' must be an integer, got 'abc'"),
    ("status.json", '{"state": "finished", "num_timesteps": true}', "resume",
     "'num_timesteps' must be an integer, got True"),
    ("curve.csv", "a,b,c\n1,2,3\n", "curves", "curve.csv is not an avmc log"),
])
def test_a_damaged_run_file_is_one_line_naming_it(tmp_path, capsys, file, content, command,
                                                  message):
    run = _run_with_logs(tmp_path / "run")
    (run / file).write_text(content)
    argv = {"eval": ["eval", "--controller", str(run), "--episodes", "1",
                     "--out", str(tmp_path / "e")],
            "resume": ["train", "--resume", str(run), "--steps", "4096"],
            "curves": ["plot", "curves", str(run), "--out", str(tmp_path / "c.png")],
            "actions": ["plot", "actions", str(run), "--out", str(tmp_path / "a.png")]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_damaged_log_rows_are_left_out(tmp_path, capsys):
    """A junk row of the right width in updates.csv and a row with an infinite step count in
    curve.csv are left out, without a warning."""
    import warnings

    from avmc.evaluation.records import read_learning_curve

    run = _run_with_logs(tmp_path / "run")
    with (run / "updates.csv").open("a") as f:
        f.write("junk,row,x\n")
    with (run / "curve.csv").open("a") as f:
        f.write("3," + "1e400," * 7 + "1\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert list(read_learning_curve(run)["timesteps"]) == [600.0, 1200.0]
        assert main(["plot", "actions", str(run), "--out", str(tmp_path / "a.png")]) == 0


def test_a_damaged_manifest_or_refinement_record_names_its_file(tmp_path):
    from avmc.errors import InputError
    from avmc.experiments.refine import _check_identity
    from avmc.rl.train import _read_manifest

    (tmp_path / "manifest.json").write_text("[]")
    with pytest.raises(InputError, match="manifest.json is not a record"):
        _read_manifest(tmp_path)
    (tmp_path / "refinement.json").write_text("[]")
    with pytest.raises(InputError, match="refinement.json is not a record"):
        _check_identity(tmp_path, {"task": "t"})


@pytest.mark.parametrize("content, message", [
    (b"1: 2\n", "a setting's name must be a word, got 1"),
    (b"? [a, b]\n: 3\n", "got a list"),
    (b"env:\n  1: 2\n", "got 1"),
    (b"env: {configuration: E}\n? {a: 1}\n: 1\n", "got a table")])
def test_a_yaml_key_that_is_no_name_is_one_line(tmp_path, capsys, content, message):
    path = tmp_path / "c.yaml"
    path.write_bytes(content)
    assert main(["train", "--config-file", str(path), "--steps", "10",
                 "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert message in err and "c.yaml" in err and len(err.strip().splitlines()) == 1


def test_an_empty_yaml_table_is_an_empty_table(tmp_path):
    from avmc.rl.config import build_config, read_overrides

    path = tmp_path / "c.yaml"
    path.write_text("env:\nlyapunov:\nseed: 3\n")
    assert read_overrides(path) == {"seed": 3}
    assert build_config(read_overrides(path)).env == build_config({}).env


def test_eval_says_when_a_run_or_a_refinement_is_evaluated_short_of_its_folder(tmp_path,
                                                                               capsys):
    """A run whose extension was killed (config 16 384 steps, status finished at 2 048) and a
    refinement whose stage 2 is unfinished are evaluated as they are, and each says so."""
    from avmc.evaluation.records import write_json

    run = _run_with_logs(tmp_path / "runs" / "seed-0")
    config = json.loads((run / "config.json").read_text())
    write_json(run / "config.json", {**config, "total_steps": 16384})
    assert main(["eval", "--controller", str(tmp_path / "runs"), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 0
    err = capsys.readouterr().err
    assert "trained 2048 of the 16384 steps" in err
    refinement = tmp_path / "refine"
    _run_with_logs(refinement / "stage-1")
    (refinement / "stage-2").mkdir()
    write_json(refinement / "stage-2" / "status.json", {"state": "running",
                                                        "num_timesteps": 0})
    assert main(["eval", "--controller", str(refinement), "--episodes", "1",
                 "--out", str(tmp_path / "e2")]) == 0
    err = capsys.readouterr().err
    assert "stage-2 not finished: evaluated stage-1" in err
    notes = json.loads((tmp_path / "e2" / "metrics.json").read_text())["controllers"][0]["notes"]
    assert any("stage-2 not finished" in n for n in notes)
    (refinement / "stage-2").rename(tmp_path / "gone")  # complete as it stands: nothing to say
    assert main(["eval", "--controller", str(refinement), "--episodes", "1",
                 "--out", str(tmp_path / "e3")]) == 0
    assert "note" not in capsys.readouterr().err


def test_a_full_disk_names_the_file_it_could_not_write(tmp_path, capsys, monkeypatch):
    import errno
    from pathlib import Path

    real = Path.write_text

    def full(self, *args, **kwargs):
        if ".metrics.json." in self.name:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    out = tmp_path / "e"
    assert main(["eval", "--controller", "hand-tuned", "--nodes", "E", "--episodes", "1",
                 "--out", str(out)]) == 1  # the machine's, as for every file (Reliability IV)
    err = capsys.readouterr().err
    assert f"cannot write {out / 'metrics.json'}: no space left on the device" in err
    assert len(err.strip().splitlines()) == 1
    assert not [p for p in out.iterdir() if "tmp" in p.name]  # no temporary file left


def test_a_finished_training_whose_model_is_gone_runs_again(tmp_path):
    """A study's training job whose model.zip was deleted is not finished: its folder is
    cleared and it trains again (its evaluations failed on every rerun before)."""
    from avmc.evaluation.records import write_json
    from avmc.experiments.jobs import _check_finished
    from avmc.experiments.study import SCALES, Study

    job = Study(SCALES["smoke"]).train("ppo", "E", 0)
    folder = job.folder(tmp_path)
    (folder / "run").mkdir(parents=True)
    write_json(folder / "job.json", {"id": job.id, "identity": "x", "spec": job.spec()})
    write_json(folder / "result.json", {"policy": str(folder / "run"), "steps": 3072})
    said = []
    (folder / "run" / "model.zip").write_bytes(b"a model")
    assert _check_finished(tmp_path, job, "x", said.append) is True
    (folder / "run" / "model.zip").unlink()
    assert _check_finished(tmp_path, job, "x", said.append) is None
    assert not folder.exists() and "run/model.zip is gone: cleared, it runs again" in said[-1]


def test_a_study_refused_before_any_job_leaves_no_empty_folder(tmp_path, monkeypatch):
    """ray.init(address="auto") with no cluster fails inside the study's lock: the folder it
    made is removed again (one the user made stays)."""
    import avmc.experiments.reproduce as reproduce_module
    from avmc.errors import InputError
    from avmc.experiments.study import SCALES, Study

    def no_cluster(*args, **kwargs):
        raise InputError("--ray-address auto: Could not find any running Ray instance")

    monkeypatch.setattr(reproduce_module, "run_jobs", no_cluster)
    for existed in (False, True):
        out = tmp_path / f"study-{existed}"
        if existed:
            out.mkdir()
        with pytest.raises(InputError, match="running Ray instance"):
            reproduce_module.reproduce(out, Study(SCALES["smoke"]), "ray", 1, "auto",
                                       log=lambda *_: None)
        assert out.exists() == existed


def test_a_refinements_learning_curve_joins_its_stages(tmp_path, capsys):
    """`plot curves` of a finished refinement draws its stages end to end (the study's
    figures do the same); a finished run without a whole episode says to train longer."""
    from avmc.rl.run import learning_curve

    refinement = tmp_path / "refine"
    for stage in (1, 2):
        _run_with_logs(refinement / f"stage-{stage}")
    curve = learning_curve(refinement / "stage-2")
    assert list(curve["timesteps"]) == [600, 1200, 2648, 3248]
    assert list(learning_curve(refinement / "stage-1")["timesteps"]) == [600, 1200]
    assert main(["plot", "curves", str(refinement), "--out", str(tmp_path / "c.png")]) == 0
    run = _run_with_logs(tmp_path / "short")
    (run / "curve.csv").write_text((run / "curve.csv").read_text().splitlines()[0] + "\n")
    assert main(["plot", "curves", str(run), "--out", str(tmp_path / "d.png")]) == 2
    assert "the run finished before any env's episode did" in capsys.readouterr().err
