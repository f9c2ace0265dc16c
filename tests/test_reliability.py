"""Results that cannot go stale, runs that cannot collide, and one-line errors for bad input."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from avmc.cli import main
from avmc.envs.reach import ReachEnv
from avmc.evaluation.records import read_csv_rows
from avmc.experiments.jobs import read_result, run_jobs
from avmc.experiments.study import EvalJob
from avmc.llm.guidance import GuidanceError, guidance_from_answer

FAST = {"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 2,
        "env": {"configuration": "E", "episode_steps": 100}, "eval_every": 10**9,
        "eval_episodes": 1, "checkpoint_every": 1024}
LIMITS = {"stiffness_n_per_m": (20.0, 1500.0), "damping_n_s_per_m": (2.0, 120.0)}


def _config_file(tmp_path: Path, **changes) -> Path:
    path = tmp_path / f"fast-{len(list(tmp_path.glob('fast-*')))}.yaml"
    path.write_text(yaml.safe_dump({**FAST, **changes}))
    return path


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


# ----------------------------------------------------------------------------- stale results
def test_a_job_made_with_other_settings_is_run_again(tmp_path):
    messages: list[str] = []
    one = EvalJob("E", 1, baseline="hand-tuned")
    run_jobs([one], tmp_path, "inline", log=messages.append)
    assert read_result(tmp_path, one).summary["final_error_m"]["n"] == 1
    two = EvalJob("E", 2, baseline="hand-tuned")  # the same id, other settings
    summary = run_jobs([two], tmp_path, "inline", log=messages.append)
    assert summary.rerun == [two.id] and summary.done == [two.id]
    assert read_result(tmp_path, two).summary["final_error_m"]["n"] == 2
    assert any("other settings" in m and "episodes 1 -> 2" in m for m in messages)
    again = run_jobs([two], tmp_path, "inline", log=messages.append)
    assert again.skipped == [two.id] and not again.done


@pytest.mark.parametrize("content", ['{"summary": {"final', "{}", "[1, 2]"])
def test_a_corrupt_result_is_named_discarded_and_run_again(tmp_path, content):
    messages: list[str] = []
    job = EvalJob("E", 1, baseline="hand-tuned")
    run_jobs([job], tmp_path, "inline", log=messages.append)
    result = job.folder(tmp_path) / "result.json"
    result.write_text(content)
    summary = run_jobs([job], tmp_path, "inline", log=messages.append)
    assert summary.rerun == [job.id] and summary.done == [job.id]
    assert any(f"jobs/{job.id}/result.json" in m and "not a valid result" in m
               for m in messages)
    assert read_result(tmp_path, job).summary["final_error_m"]["n"] == 1


# ----------------------------------------------------------------------------- run folders
def _train(tmp_path: Path, out: Path, *extra: str, steps: int = 2048, **changes) -> list[str]:
    config = _config_file(tmp_path, total_steps=steps, **changes)
    return [sys.executable, "-m", "avmc.cli", "train", "--config-file", str(config),
            "--out", str(out), *extra]


@pytest.mark.slow
def test_a_second_writer_gets_a_one_line_error(tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen(_train(tmp_path, out, steps=20480), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    lock = out / "seed-0" / ".lock"
    deadline = time.time() + 60
    while not (lock.exists() and lock.read_text().strip()) and time.time() < deadline:
        time.sleep(0.05)
    second = subprocess.run(_train(tmp_path, out, steps=20480), capture_output=True, text=True,
                            timeout=120)
    first.kill()
    first.wait()
    assert second.returncode == 2
    assert second.stderr.count("\n") == 1 and f"in use by avmc process {first.pid}" in \
        second.stderr


def test_a_seed_given_twice_is_refused(tmp_path, capsys):
    assert main(["train", "--seeds", "0,0", "--out", str(tmp_path / "r")]) == 2
    assert "seed 0 is given twice" in _one_line(capsys)
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_a_finished_run_refuses_other_settings_and_extends_to_more_steps(tmp_path, capsys):
    out = tmp_path / "run"
    config = _config_file(tmp_path, total_steps=2048)
    assert main(["train", "--config-file", str(config), "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["train", "--config-file", str(config), "--algo", "lyapunov-ppo",
                 "--out", str(out)]) == 2
    assert "algo 'ppo' -> 'lyapunov-ppo'" in _one_line(capsys)
    assert main(["train", "--resume", str(out), "--algo", "lyapunov-ppo"]) == 2
    assert "other settings" in _one_line(capsys)
    # more steps are allowed: the run goes on from where it finished
    assert main(["train", "--resume", str(out), "--steps", "4096"]) == 0
    status = json.loads((out / "seed-0" / "status.json").read_text())
    assert status["state"] == "finished" and status["num_timesteps"] >= 4096
    rows = read_csv_rows(out / "seed-0" / "curve.csv")
    assert [int(r["episode"]) for r in rows] == list(range(len(rows)))
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--steps", "2048"]) == 2
    assert "already trained" in _one_line(capsys)


@pytest.mark.slow
def test_an_extension_that_cannot_write_leaves_the_finished_policy_whole(tmp_path, capsys):
    """A file size limit (or a full disk) during `train --resume --steps MORE`: the run fails,
    and its finished model, normalisation and status stay as they were, and load."""
    import resource

    from stable_baselines3 import PPO

    out = tmp_path / "run"
    # no checkpoint on the way: the first write to fail is the final model's, over model.zip
    config = _config_file(tmp_path, total_steps=2048, checkpoint_every=10**9)
    assert main(["train", "--config-file", str(config), "--out", str(out)]) == 0
    run = out / "seed-0"
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    limit = len(before["model.zip"]) // 2  # no model or checkpoint fits

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = subprocess.run([sys.executable, "-m", "avmc.cli", "train", "--resume", str(out),
                           "--steps", "4096"], preexec_fn=small_files, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode != 0
    for name in ("model.zip", "vecnormalize.pkl", "status.json"):
        assert (run / name).read_bytes() == before[name], name
    assert json.loads((run / "status.json").read_text())["num_timesteps"] == 2048
    assert not [p for p in run.rglob(".*tmp*")]  # no temporary file left behind
    PPO.load(run / "model.zip", device="cpu")
    # config.json holds the budget asked for: a resume without the limit reaches it
    assert main(["train", "--resume", str(out)]) == 0
    assert json.loads((run / "status.json").read_text())["num_timesteps"] >= 4096


@pytest.mark.slow(weight=8)
def test_every_budget_is_whole_rollouts_and_said_before_training(tmp_path, capsys):
    """One rule for train, refine and config files: N steps train ceil(N / rollout) rollouts
    (at least one a stage), config.json and status.json say so, and a note says it first."""
    from avmc.cli.training import _say_the_budget
    from avmc.experiments.refine import stage_budgets
    from avmc.rl.config import build_config, whole_rollouts

    assert whole_rollouts(100, 2048) == [2048] and whole_rollouts(4096, 2048) == [4096]
    assert stage_budgets(3072, 3, 2048) == [2048] * 3  # was refused: less than a rollout each
    assert stage_budgets(5000, 2, 1024) == [2048, 3072]  # 5 rollouts, the later stage one more
    assert stage_budgets(184_320, 3, 2048) == [61_440] * 3  # the quick study's, unchanged
    assert build_config({"total_steps": 5000}).total_steps == 6144
    _say_the_budget(3072, stage_budgets(3072, 3, 2048), 2048)
    assert "3072 steps trains 6144 (3 stages: 2048 + 2048 + 2048)" in capsys.readouterr().err
    out = tmp_path / "run"
    assert main(["train", "--config-file", str(_config_file(tmp_path)), "--steps", "100",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "a budget of 100 steps trains 512: PPO learns from whole rollouts of 512" in err
    assert json.loads((out / "seed-0" / "config.json").read_text())["total_steps"] == 512
    assert json.loads((out / "seed-0" / "status.json").read_text())["num_timesteps"] == 512
    assert "/100 steps" not in err


def _kill_at_checkpoint(command: list[str], status_path: Path, checkpoint: int) -> None:
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            status = json.loads(status_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            status = {}
        if status.get("checkpoint", 0) >= checkpoint:
            break
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()


@pytest.mark.slow(weight=35)
def test_killed_and_resumed_twice_the_curve_equals_an_uninterrupted_run(tmp_path):
    """Episodes (600 steps on 4 envs = 2400 env steps) outlast the checkpoint interval (1024):
    resuming must continue the episodes in flight, or the curve would lose every one."""
    changes = {"env": {"configuration": "E"}, "checkpoint_every": 1024}
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert subprocess.run(_train(tmp_path, straight, steps=6144, **changes)).returncode == 0
    status = killed / "seed-0" / "status.json"
    _kill_at_checkpoint(_train(tmp_path, killed, steps=6144, **changes), status, 2048)
    first_stop = json.loads(status.read_text())["checkpoint"]
    _kill_at_checkpoint([sys.executable, "-m", "avmc.cli", "train", "--resume", str(killed)],
                        status, first_stop + 1024)
    assert main(["train", "--resume", str(killed)]) == 0
    a = read_csv_rows(straight / "seed-0" / "curve.csv")
    b = read_csv_rows(killed / "seed-0" / "curve.csv")
    assert len(a) == len(b) >= 8
    assert [r["timesteps"] for r in a] == [r["timesteps"] for r in b]
    np.testing.assert_allclose([float(r["return"]) for r in a],
                               [float(r["return"]) for r in b], rtol=1e-6)
    manifest = json.loads((killed / "seed-0" / "manifest.json").read_text())
    assert len(manifest["segments"]) >= 2
    assert manifest["wall_time_s"] >= sum(s.get("wall_s", 0.0) for s in manifest["segments"])


# ----------------------------------------------------------------------------- bad settings
@pytest.mark.parametrize("key, value", [("learning_rate", float("inf")),
                                        ("log_std_init", float("nan")),
                                        ("clip_range", float("inf"))])
def test_non_finite_settings_are_refused_before_anything_is_made(tmp_path, capsys, key, value):
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump({key: value}))
    out = tmp_path / "run"
    assert main(["train", "--config-file", str(config), "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert key in err and str(config) in err
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["eval", "--episodes", "1"],
    ["train", "--steps", "512"],
    ["tune-baseline", "--trials", "1", "--episodes-per-trial", "1"],
])
def test_an_out_that_is_a_file_is_refused_before_the_work(tmp_path, capsys, argv):
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    assert main([*argv, "--out", str(blocker)]) == 2
    assert "is not a folder" in _one_line(capsys)


def test_render_to_a_folder_is_refused(tmp_path, capsys):
    folder = tmp_path / "clip.mp4"
    folder.mkdir()
    assert main(["render", "--out", str(folder)]) == 2
    assert "is a folder" in _one_line(capsys)


def test_a_full_disk_is_one_line(tmp_path, capsys, monkeypatch):
    import avmc.evaluation.records as records

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "m.json"))

    monkeypatch.setattr(records.os, "replace", full)
    assert main(["eval", "--nodes", "E", "--episodes", "1", "--out", str(tmp_path)]) == 1
    assert "No space left on device" in _one_line(capsys)


def test_a_string_in_a_gain_files_action_is_one_line(tmp_path, capsys):
    path = tmp_path / "gains.json"
    path.write_text(json.dumps({"configuration": "E", "action": ["fast", 0.1]}))
    assert main(["eval", "--controller", str(path), "--nodes", "E", "--out",
                 str(tmp_path / "o")]) == 2
    assert "action must be 2 finite numbers" in _one_line(capsys)


def test_metrics_are_strict_json_even_with_one_episode(tmp_path):
    assert main(["eval", "--nodes", "E", "--episodes", "1", "--out", str(tmp_path)]) == 0

    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    metrics = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=refuse)
    assert metrics["final_error_m"]["ci95"] is None and metrics["final_error_m"]["n"] == 1


def test_an_empty_or_apologetic_answer_is_not_an_all_clear_guidance():
    for answer in ("I'm sorry, I can't judge this. {}", '{"rationale": "fine"}',
                   '{"labels": {"rigid": false}, "weights": {}, "thresholds": {}}'):
        with pytest.raises(GuidanceError, match="schema violation"):
            guidance_from_answer(answer, LIMITS)


def test_unknown_reset_options_are_refused():
    env = ReachEnv(configuration="E")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"scenery": None})
