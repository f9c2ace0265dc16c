"""Clients IV (issue 52): what a user of Gymnasium and of the command line meets."""

from __future__ import annotations

import gymnasium as gym
import pytest

import avmc
from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError


def test_the_config_positionally_and_nodes_as_the_command_line_says():
    """Clients IV item 9: ReachEnv(EnvConfig(...)) and gym.make(..., nodes="E")."""
    env = ReachEnv(EnvConfig(configuration="E"))
    assert env.config.configuration == "E" and env.render_mode is None
    assert gym.make(avmc.ENV_ID, nodes="6-E").unwrapped.config.configuration == "6-E"
    with pytest.raises(InputError, match="configuration= or nodes="):
        ReachEnv(nodes="E", configuration="E")


def test_bare_avmc_lists_its_commands(capsys):
    """Clients IV item 12: `avmc` alone names the commands (exit 2, as any usage error)."""
    from avmc.cli import main

    assert main([]) == 2
    err = capsys.readouterr().err
    for command in ("train", "eval", "reproduce", "advise", "certify"):
        assert command in err


def test_every_command_help_opens_with_what_it_does(capsys):
    """Clients IV item 12: `avmc eval --help` has a description line, as every command."""
    from avmc.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    assert all(p.description for p in commands.values())
    assert commands["eval"].description.startswith("Evaluate a controller")


def test_dir_avmc_lists_the_api_not_its_imports():
    """Clients IV item 12: no import_module, register or registry in dir(avmc)."""
    names = set(dir(avmc))
    assert {"ReachEnv", "EnvConfig", "LyapunovPPO", "ENV_ID"} <= names
    assert not {"import_module", "register", "registry"} & names


def test_robustness_order_and_one_line_per_run_folder(tmp_path, capsys):
    """Clients IV item 4: `--controller hand-tuned RUN_ON_E` as `RUN_ON_E hand-tuned`; item 1:
    `plot curves A B` draws one line per folder, its seeds pooled, never merged by algo."""
    import csv
    import shutil

    import yaml

    from avmc.cli import main
    from avmc.experiments.plots import _curve, run_groups

    tiny = {"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 1,
            "env": {"configuration": "E", "episode_steps": 60}, "eval_every": 10**9,
            "eval_episodes": 1, "checkpoint_every": 1024}
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(tiny))
    assert main(["train", "--config-file", str(config), "--steps", "512",
                 "--out", str(tmp_path / "run")]) == 0
    # item 7: a budget below a finished run's is refused in one line, nothing retrained
    capsys.readouterr()
    assert main(["train", "--resume", str(tmp_path / "run"), "--steps", "256"]) == 2
    err = capsys.readouterr().err
    last = err.splitlines()[-1]  # (after the note on rounding the budget to rollouts)
    assert last.startswith("avmc: error:") and "already trained for 512 steps" in last, err
    assert "Traceback" not in err
    shutil.copytree(tmp_path / "run", tmp_path / "other")  # another experiment, same algo
    groups = run_groups([tmp_path / "run", tmp_path / "other"], None, "curve.csv", _curve)
    assert list(groups) == ["run (ppo E)", "other (ppo E)"]
    assert all(len(curves) == 1 for curves in groups.values())
    assert main(["plot", "curves", str(tmp_path / "run"), str(tmp_path / "other"), "--label",
                 "fused", "sb3", "--out", str(tmp_path / "c.png")]) == 0
    assert main(["plot", "curves", str(tmp_path / "run"), str(tmp_path / "other"), "--label",
                 "one", "--out", str(tmp_path / "d.png")]) == 2
    assert "one label per run folder" in capsys.readouterr().err
    # item 2: an rl-zoo3 experiment folder evaluates (its final model and its statistics)
    zoo = tmp_path / "logs" / "ppo" / "avmc-PandaReach-v1_1"
    (zoo / "avmc-PandaReach-v1").mkdir(parents=True)
    shutil.copy(tmp_path / "run" / "seed-0" / "model.zip", zoo / "avmc-PandaReach-v1.zip")
    shutil.copy(tmp_path / "run" / "seed-0" / "vecnormalize.pkl",
                zoo / "avmc-PandaReach-v1" / "vecnormalize.pkl")
    (zoo / "avmc-PandaReach-v1" / "config.yml").write_text("[]\n")
    assert main(["eval", "--controller", str(zoo), "--episodes", "1",
                 "--out", str(tmp_path / "zoo-eval")]) == 0
    import json

    record = json.loads((tmp_path / "zoo-eval" / "metrics.json").read_text())
    assert record["controllers"][0]["normalisation"].endswith(
        "avmc-PandaReach-v1/vecnormalize.pkl")
    assert record["env_config"]["configuration"] == "E"  # from its action size
    out = tmp_path / "robust"
    assert main(["robustness", "--controller", "hand-tuned", str(tmp_path / "run"),
                 "--episodes", "1", "--filters", "none", "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "robustness.csv").open()))
    assert rows[0]["controller"] == "hand-tuned"  # in the order given
    assert len({r["controller"] for r in rows}) == 2


@pytest.mark.slow(weight=20)
def test_a_run_stopped_by_ctrl_c_says_interrupted_and_resumes(tmp_path):
    """Clients IV item 7: status.json says "interrupted" after SIGINT, not "running"."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    import yaml

    tiny = {"n_envs": 2, "rollout_steps": 256, "batch_size": 64, "n_epochs": 1,
            "env": {"configuration": "E", "episode_steps": 60}, "eval_every": 10**9,
            "eval_episodes": 1, "checkpoint_every": 256}
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(tiny))
    run = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "avmc.cli", "train", "--config-file",
                                str(config), "--steps", "100000", "--out", str(run)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    status = run / "seed-0" / "status.json"
    deadline = time.time() + 120
    while not (status.exists() and json.loads(status.read_text())["checkpoint"] >= 512):
        assert time.time() < deadline and process.poll() is None
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGINT)
    output = process.communicate(timeout=60)[0]
    assert process.returncode == 130, output
    assert "avmc train --resume" in output
    record = json.loads(status.read_text())
    assert record["state"] == "interrupted" and record["num_timesteps"] >= 512
    assert json.loads((run / "seed-0" / "manifest.json").read_text())["state"] == "interrupted"


def test_a_stage_too_short_for_an_episode_is_said_before_training(capsys, tmp_path):
    """Clients IV item 8: refine at 2048 steps gives each stage 683 steps over 8 envs: no
    episode of 600 steps ends, and the note says curve.csv will be empty."""
    from avmc.cli.training import _say_an_empty_curve
    from avmc.experiments.refine import stage_budgets
    from avmc.rl.config import TrainConfig

    config = TrainConfig()
    budgets = stage_budgets(2048, 3, config.rollout_steps)
    _say_an_empty_curve(tmp_path / "stage-1", config, budgets[0])
    err = capsys.readouterr().err
    assert "curve.csv will be empty" in err and "stage-1" in err
    _say_an_empty_curve(tmp_path / "stage-1", config, 300_000)
    assert capsys.readouterr().err == ""


def test_the_offline_reader_clamps_its_own_thresholds_silently():
    """Clients IV item 10: no clamp note for a threshold the text never stated; one where it
    stated a number beyond the bounds."""
    from avmc.control.configuration import NodeConfiguration
    from avmc.control.gains import GainBox
    from avmc.llm.advisors import make_advisor
    from avmc.llm.shaping import gain_limits

    advisor = make_advisor("offline", gain_limits(GainBox(NodeConfiguration.parse("E"))))
    assert advisor.advise("reach fast, touching is fine", None, 1).notes == []
    notes = advisor.advise("never press it with more than 500 N", None, 1).notes
    assert len(notes) == 1 and notes[0].startswith("thresholds.force_n 500")


def test_the_reader_training_reports_within_epochs_with_an_eta(monkeypatch):
    """Clients IV item 5: `avmc train-reader` is never silent for minutes: a line with an ETA
    at least every PROGRESS_EVERY_S within an epoch, and after each epoch."""
    pytest.importorskip("torch")
    from avmc.llm import adapter
    from avmc.llm.encoder import load_encoder

    monkeypatch.setattr(adapter, "PROGRESS_EVERY_S", 0.0)
    lines: list[str] = []
    texts = ["move fast", "hurry up", "move smoothly", "glide softly"]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no torch UserWarning on the way
        adapter.train_classifier(load_encoder(), texts, [0, 0, 1, 1], 2, layers=1, rank=2,
                                 epochs=2, batch=2, log=lines.append)
    within = [line for line in lines if "texts (" in line]
    assert len(within) == 4 and all("ETA" in line for line in lines)
    assert lines[-1].startswith("epoch 2/2 on 4 texts") and lines[-1].endswith("ETA 0 s)")


def test_the_shipped_zoo_hyperparameters_are_the_papers():
    """Clients IV item 2: assets/rl_zoo3_ppo.yml (for rl-zoo3's --conf-file) says what
    TrainConfig's defaults say, so the two cannot drift apart."""
    from importlib import resources

    import yaml

    from avmc.rl.config import TrainConfig

    text = resources.files("avmc.assets").joinpath("rl_zoo3_ppo.yml").read_text()
    zoo = yaml.safe_load(text)[avmc.ENV_ID]
    c = TrainConfig()
    assert zoo["n_envs"] * zoo["n_steps"] == c.rollout_steps and zoo["n_envs"] == c.n_envs
    assert zoo["n_timesteps"] == c.total_steps and zoo["normalize"] is True
    for key in ("batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda", "clip_range",
                "ent_coef", "vf_coef", "max_grad_norm"):
        assert zoo[key] == getattr(c, key), key
    units = list(c.hidden_units)
    assert f"pi=[{units[0]},{units[1]}]" in zoo["policy_kwargs"].replace(" ", "")
    assert f"log_std_init={c.log_std_init}" in zoo["policy_kwargs"]
