"""The avmc command line: outputs on good input, one-line errors on bad input."""

import json

import imageio.v2 as imageio
import numpy as np
import pytest

from avmc.cli import main
from avmc.envs.config import EnvConfig
from avmc.envs.families import family_settings

KEYS = ("final_error_m", "reach_time_s", "success_rate", "peak_force_n", "mean_force_n",
        "contact_fraction", "return", "torque_rms_nm")


@pytest.mark.parametrize("controller", ["hand-tuned", "best-fixed"])
def test_eval_writes_metrics_and_traces(tmp_path, controller):
    out = tmp_path / controller
    assert main(["eval", "--controller", controller, "--config", "6-E", "--episodes", "3",
                 "--seed", "1", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in KEYS:
        assert set(metrics[key]) == {"mean", "ci95", "n"}
    assert metrics["final_error_m"]["n"] == 3
    assert metrics["manifest"]["seed"] == 1 and "mujoco" in metrics["manifest"]["versions"]
    traces = np.load(out / "traces.npz")
    assert traces["error_m"].shape == (3, 600) and traces["gains"].shape == (3, 600, 5)
    assert traces["torque_nm"].shape == (3, 600, 7)


def test_reward_weights_and_family_reach_the_env(tmp_path):
    out = tmp_path / "ev"
    assert main(["eval", "--controller", "hand-tuned", "--nodes", "E", "--episodes", "1",
                 "--lambda-torque", "1e-6", "--lambda-force", "0", "--family", "fragile",
                 "--out", str(out)]) == 0
    env = json.loads((out / "metrics.json").read_text())["env_config"]
    assert env["lambda_torque"] == 1e-6 and env["lambda_force"] == 0.0
    assert env["obstacle_cost_range"] == [0.01, 100.0] and env["observe_obstacle_cost"]


def test_tune_baseline_then_eval_its_file(tmp_path):
    assert main(["tune-baseline", "--config", "E", "--trials", "3", "--episodes-per-trial", "1",
                 "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "best_fixed.json").read_text())
    assert record["configuration"] == "E" and len(record["action"]) == 2
    assert len(record["history"]) == 3
    assert record["train_mean_return"] == max(record["history"])
    assert main(["eval", "--controller", str(tmp_path / "best_fixed.json"), "--config", "E",
                 "--episodes", "1", "--out", str(tmp_path / "ev")]) == 0
    # gains tuned for E do not fit 4-6-E
    assert main(["eval", "--controller", str(tmp_path / "best_fixed.json"), "--config", "4-6-E",
                 "--episodes", "1", "--out", str(tmp_path / "ev2")]) == 2
    # without --nodes the file's own configuration is taken, as a bare zip's is
    assert main(["eval", "--controller", str(tmp_path / "best_fixed.json"), "--episodes", "1",
                 "--out", str(tmp_path / "ev3")]) == 0
    assert json.loads((tmp_path / "ev3" / "metrics.json").read_text())["env_config"][
        "configuration"] == "E"


def test_hand_written_gains_file(tmp_path):
    path = tmp_path / "gains.json"
    path.write_text(json.dumps({"configuration": "E", "gains": {"Kp_E": 300, "Kd_E": 40}}))
    assert main(["eval", "--controller", str(path), "--config", "E", "--episodes", "2",
                 "--out", str(tmp_path / "a")]) == 0
    assert main(["eval", "--controller", "hand-tuned", "--config", "E", "--episodes", "2",
                 "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert a["return"] == b["return"]  # the same gains as the hand-tuned baseline


@pytest.mark.slow(weight=24)
def test_render_gif(tmp_path):
    out = tmp_path / "clip.gif"
    assert main(["render", "--controller", "hand-tuned", "--config", "E", "--seed", "2",
                 "--out", str(out)]) == 0
    frames = imageio.mimread(out)
    assert len(frames) > 50 and frames[0].shape[:2] == (480, 640)
    assert np.std(frames[0]) > 5  # not a blank image
    # a PNG is the episode's last frame, rendered once (not 76 frames of which one is kept)
    assert main(["render", "--controller", "hand-tuned", "--config", "E", "--seed", "2",
                 "--out", str(tmp_path / "last.png")]) == 0
    last = imageio.imread(tmp_path / "last.png")
    assert np.abs(last[..., :3].astype(int) - frames[-1][..., :3].astype(int)).mean() < 2


@pytest.mark.parametrize("argv, message", [
    (["eval", "--config", "4-7-E", "--out", "x"], "unknown node"),
    (["eval", "--controller", "nope", "--out", "x"], "neither one of hand-tuned, best-fixed"),
    (["eval", "--episodes", "-3", "--out", "x"], "positive integer"),
    (["eval", "--episodes", "nan", "--out", "x"], "positive integer"),
    (["eval", "--seed", "-1", "--out", "x"], "seed >= 0"),
    (["render", "--out", "clip.avi"], ".mp4, .gif or .png"),
    (["eval", "--lambda-torque=-1e-4", "--out", "x"], "number >= 0"),
    (["eval", "--lambda-force", "inf", "--out", "x"], "number >= 0"),
    (["eval", "--family", "glass", "--out", "x"], "invalid choice"),
    (["fly"], "invalid choice"),
])
def test_bad_arguments_give_one_line(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("content, message", [
    ('{"configuration": "4-6-E", "action": [0, 0, 0, 0, 0, 0, "nan", 0]}', "finite"),
    ('{"configuration": "4-6-E", "action": [5, 0, 0, 0, 0, 0, 0, 0]}', "[-1, 1]"),
    ('{"gains": {}}', "not a fixed-gain file"),
    ('{"configuration": "E", "gains": {"Kp_E": 100}}', "exactly Kp_E, Kd_E"),
    ('{"configuration": "E", "gains": {"Kp_E": -5, "Kd_E": 10}}', "must be finite and >= 0"),
    ('{"configuration": "E", "gains": {"Kp_E": "nan", "Kd_E": 10}}', "must be finite and >= 0"),
    ('{"configuration": "E", "gains": {"Kp_E": 1e6, "Kd_E": 10}}', "outside the action box"),
    ("not json", "Expecting value"),
])
def test_bad_controller_files(tmp_path, capsys, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    config = json.loads(content).get("configuration", "4-6-E") if "{" in content else "4-6-E"
    assert main(["eval", "--controller", str(path), "--config", config, "--episodes", "1",
                 "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


def test_sweep_takes_the_env_options_it_does_not_sweep(tmp_path, monkeypatch):
    import avmc.experiments.sweeps as sweeps

    seen = []
    real = sweeps.fixed_gain_sweep
    monkeypatch.setattr(sweeps, "fixed_gain_sweep",
                        lambda reading, episodes, env=None: seen.append(env) or real(
                            reading, episodes, env))
    assert main(["sweep", "--reading", "literal", "--episodes", "1", "--torque-limit", "franka",
                 "--safety-filter", "tank", "--family", "fragile", "--out", str(tmp_path)]) == 0
    env = seen[0]
    assert (env.torque_limit, env.safety_filter, env.obstacle_cost_range) == (
        "franka", "tank", EnvConfig(**family_settings("fragile")).obstacle_cost_range)
    # every output says what it was made with (Clients IV item 6)
    import json

    record = json.loads((tmp_path / "sweep-literal.json").read_text())
    assert record["env_config"]["torque_limit"] == "franka" and record["episodes"] == 1
    assert json.loads((tmp_path / "manifest.json").read_text())["env_config"][
        "safety_filter"] == "tank"
    mechanism = (tmp_path / "mechanism.md").read_text()
    assert "`torque_limit` = franka" in mechanism and "`safety_filter` = tank" in mechanism
    assert main(["sweep", "--nodes", "E", "--out", str(tmp_path)]) == 2  # it sweeps them
