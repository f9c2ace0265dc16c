"""PPO and Lyapunov PPO: the constraint's pieces, configs, run folders, kill-and-resume."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th

from avmc.cli import main
from avmc.rl.config import build_config, read_overrides
from avmc.rl.lyapunov import (
    LyapunovCritic,
    LyapunovPPO,
    LyapunovSettings,
    combine_advantages,
    descent_violation,
    dual_ascent,
    energy_descent,
    goal_observation,
    lambda_returns,
    task_cost,
    violation_advantage,
)
from avmc.rl.train import build_model, make_vec_env

FAST = {"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 2,
        "env": {"configuration": "E", "episode_steps": 100}, "eval_every": 10**9,
        "eval_episodes": 1, "checkpoint_every": 1024}


def test_critic_is_nonnegative_everywhere():
    critic = LyapunovCritic(30)
    x = th.randn(10_000, 30) * 100.0
    assert (critic(x) >= 0).all()


def test_cost_and_goal_state():
    settings = LyapunovSettings()
    obs = np.zeros(12)  # E only: [p, v, e], target
    obs[6:9] = [0.3, 0.0, 0.0]  # 0.3 m error -> cost 1
    obs[3:6] = [0.0, 1.0, 0.0]  # 1 m/s -> cost 1
    obs[9:] = [0.5, 0.0, 0.4]
    assert task_cost(obs, 1, settings) == pytest.approx(2.0)
    goal = goal_observation(obs, 1)
    assert task_cost(goal, 1, settings) == 0.0
    np.testing.assert_allclose(goal[0:3], obs[9:12])


def test_lambda_returns_equal_discounted_cost_without_bootstrap():
    costs = np.array([[1.0], [1.0], [1.0]])
    zeros = np.zeros((3, 1))
    targets = lambda_returns(costs, zeros, np.zeros(1), zeros, np.ones(1), 0.5, 1.0)
    np.testing.assert_allclose(targets[:, 0], [1.75, 1.5, 1.0])


def test_violation_advantage_removes_the_state_dependent_part():
    """With an exact critic, Delta varies along a trajectory but its action-dependent part is 0."""
    gamma, n = 0.9, 50
    costs = (0.95 ** np.arange(n + 200))[:, None]  # a converging trajectory, long tail
    exact = np.array([[sum(gamma**k * costs[t + k, 0] for k in range(200))] for t in range(n + 1)])
    values, last_values = exact[:n], exact[n]
    starts = np.zeros((n, 1))
    targets = lambda_returns(costs[:n], values, last_values, starts, np.zeros(1), gamma, 0.95)
    np.testing.assert_allclose(violation_advantage(targets, values), 0.0, atol=1e-6)
    delta = descent_violation(values[:, 0], exact[1:, 0], costs[:n, 0], 0.1)
    assert np.ptp(delta) > 0.1  # the raw violation is far from constant across states
    # an action that lands in a state with higher L than expected is penalised
    worse = values.copy()
    worse[10] += 1.0
    targets = lambda_returns(costs[:n], worse, last_values, starts, np.zeros(1), gamma, 0.0)
    assert violation_advantage(targets, worse)[9, 0] == pytest.approx(gamma)


def test_multiplier_rises_with_violations_and_falls_without():
    settings = LyapunovSettings(multiplier_learning_rate=0.1)
    rng = np.random.default_rng(0)
    cost = rng.uniform(0.5, 1.0, 256)
    rising = rng.uniform(1.0, 2.0, 256)  # L grows along transitions: violations
    multiplier = 0.0
    for _ in range(20):
        multiplier = dual_ascent(multiplier, descent_violation(
            np.zeros(256), rising, cost, settings.descent_rate).mean(), settings)
    assert multiplier > 1.0
    for _ in range(200):  # L falls faster than c * cost: no violation
        multiplier = dual_ascent(multiplier, descent_violation(
            np.full(256, 5.0), np.full(256, 1.0), cost, settings.descent_rate).mean(), settings)
    assert multiplier == 0.0


def test_constraint_on_a_synthetic_rollout():
    """The algorithm's own post-processing: injected violations raise lambda_L, none lower it."""
    config = build_config({**FAST, "algo": "lyapunov-ppo", "normalize_observations": False,
                           "normalize_rewards": False,
                           "lyapunov": {"multiplier_learning_rate": 0.5}})
    model = build_model(config, make_vec_env(config, 0), Path("/tmp/unused"))
    assert isinstance(model, LyapunovPPO)

    class CostCritic(th.nn.Module):  # L = 20 c: decreasing costs satisfy the descent condition
        def forward(self, obs):
            return 20 * th.as_tensor(task_cost(obs.numpy(), 1, model.lyapunov))

    model.lyapunov_critic = CostCritic()
    buffer = model.rollout_buffer
    n, e = buffer.buffer_size, buffer.n_envs

    def fill(errors):
        buffer.observations[:] = 0.0
        buffer.observations[:, :, 6] = errors[:, None]
        buffer.episode_starts[:] = 0.0
        buffer.advantages[:] = 1.0
        model._last_obs = np.zeros((e, 12), dtype=np.float32)
        model._last_obs[:, 6] = errors[-1] * (errors[-1] / errors[-2])
        model._last_episode_starts = np.zeros(e, dtype=bool)
        model._apply_constraint(buffer)

    model.multiplier = 1.0
    fill(0.3 * 0.99 ** np.arange(n))  # converging: Delta < 0 everywhere
    assert model.last_lyapunov_stats["decrease_rate_batch"] == 1.0
    assert model.multiplier < 1.0
    model.multiplier = 0.0
    fill(0.05 * 1.01 ** np.arange(n))  # diverging: every transition violates
    assert model.last_lyapunov_stats["decrease_rate_batch"] == 0.0
    assert model.multiplier > 0.0
    # the combined advantage shrinks by 1 + lambda_L and penalises normalised violations
    adv = combine_advantages(np.zeros(4), np.array([0.0, 1.0, 2.0, 3.0]), 1.0)
    assert adv[0] > adv[-1] and adv.mean() == pytest.approx(0.0)
    reward = np.array([3.0, 2.0, 1.0, 0.0]) * 1e-3  # tiny reward advantages still count fully
    np.testing.assert_allclose(combine_advantages(reward, np.arange(4.0), 1.0),
                               combine_advantages(reward * 1e3, np.arange(4.0), 1.0), rtol=1e-4)


def test_energy_descent_charges_gain_changes_and_cuts_at_episode_starts():
    energies = np.array([[3.0, 1.0], [2.5, 1.2], [2.0, 5.0]])  # (n, e) after each step
    starts = np.array([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
    delta = energy_descent(energies, np.array([3.5, np.nan]), starts)
    np.testing.assert_allclose(delta, [[-0.5, 0.0], [-0.5, 0.2], [0.0, 3.8]])
    # a missing energy (an aborted step) is no violation
    assert energy_descent(np.array([[np.nan]]), np.array([1.0]), np.zeros((1, 1)))[0, 0] == 0.0


def test_env_reports_the_strict_energy_after_each_step():
    from avmc.envs.reach import CROSS_TIME_S, ReachEnv

    env = ReachEnv(configuration="E", report_stored_energy=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert info["stored_energy_j"] == pytest.approx(
        env.stored_energy_j(cross_time_s=CROSS_TIME_S), rel=1e-12)
    plain = ReachEnv(configuration="E")
    plain.reset(seed=0)
    assert "stored_energy_j" not in plain.step(np.zeros(plain.action_space.shape,
                                                        dtype=np.float32))[4]


def test_energy_candidate_trains_on_the_injected_energy(tmp_path):
    """Lyapunov PPO with the energy candidate: the env's energies reach the constraint, the
    exploration's gain changes inject energy on a share of the steps and lambda_L rises;
    no falsifier runs; the certificate check of the run has no learned candidate."""
    from avmc.rl.certificate import certify_run

    config_file = _write_fast_config(tmp_path / "fast.yaml", 1024)
    import yaml

    config = yaml.safe_load(config_file.read_text())
    config["lyapunov"] = {"candidate": "energy", "multiplier_learning_rate": 0.5}
    config_file.write_text(yaml.safe_dump(config))
    assert main(["train", "--algo", "lyapunov-ppo", "--config-file", str(config_file),
                 "--out", str(tmp_path / "run")]) == 0
    row = _curve(tmp_path / "run" / "seed-0")[-1]
    assert float(row["lyapunov_multiplier"]) > 0.0
    assert 0.0 < float(row["decrease_rate_batch"]) < 1.0
    from avmc.rl.policy import load_model

    model, _, _ = load_model(tmp_path / "run" / "seed-0")
    assert model.energy_candidate and len(model.counterexamples) == 0
    report, _, _ = certify_run(tmp_path / "run", tmp_path / "cert", 1, 5, 0)
    assert set(report.candidates) == {"physical", "strict"}


@pytest.mark.parametrize("content, suffix, message", [
    ("learning_rat = 0.1\n", ".toml", "learning_rat: unknown key"),
    ("gamma = 2.0\n", ".toml", "gamma: Input should be less than or equal to 1"),
    ("[env]\nconfiguration = '4-5-E'\n", ".toml", "env.configuration"),
    ("algo: sac\n", ".yaml", "algo: Input should be 'ppo' or 'lyapunov-ppo'"),
    ("rollout_steps: 1001\n", ".yaml", "multiple of n_envs"),
    ("[broken\n", ".toml", "is not valid"),
    ("- 1\n- 2\n", ".yaml", "must hold a table"),
    ("x = 1\n", ".ini", "must end in .toml, .yaml or .yml"),
])
def test_bad_config_files_are_rejected_with_the_key(tmp_path, capsys, content, suffix, message):
    path = tmp_path / f"config{suffix}"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        build_config(read_overrides(path))
    assert message in str(err.value)
    assert main(["train", "--config-file", str(path), "--out", str(tmp_path / "run")]) == 2
    assert message in capsys.readouterr().err


def _curve(folder: Path) -> list[dict]:
    with (folder / "curve.csv").open() as f:
        return list(csv.DictReader(f))


def _write_fast_config(path: Path, steps: int) -> Path:
    import yaml

    path.write_text(yaml.safe_dump({**FAST, "total_steps": steps}))
    return path


@pytest.mark.slow(weight=17)
def test_kill_and_resume_continue_without_gaps_or_duplicates(tmp_path):
    steps = 8192
    config_file = _write_fast_config(tmp_path / "fast.yaml", steps)
    # reference: an uninterrupted run
    assert main(["train", "--config-file", str(config_file), "--seeds", "3",
                 "--out", str(tmp_path / "straight")]) == 0
    straight = json.loads((tmp_path / "straight/seed-3/status.json").read_text())
    # the same run, killed with SIGKILL after its second checkpoint, then resumed
    run = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-m", "avmc.cli", "train", "--config-file", str(config_file),
         "--seeds", "3", "--out", str(run)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    status_path = run / "seed-3" / "status.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        status = json.loads(status_path.read_text()) if status_path.exists() else {}
        if status.get("checkpoint", 0) >= 2048:
            break
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    status = json.loads(status_path.read_text())
    assert status["state"] == "running" and status["checkpoint"] < steps
    assert main(["train", "--resume", str(run)]) == 0
    resumed = json.loads(status_path.read_text())
    assert resumed["state"] == "finished"
    assert resumed["num_timesteps"] == straight["num_timesteps"] >= steps
    rows = _curve(run / "seed-3")
    assert [int(r["episode"]) for r in rows] == list(range(len(rows)))  # no gaps, no repeats
    timesteps = [int(r["timesteps"]) for r in rows]
    assert timesteps == sorted(timesteps) and timesteps[-1] <= resumed["num_timesteps"]
    assert len(rows) >= 0.8 * len(_curve(tmp_path / "straight/seed-3"))
    manifest = json.loads((run / "seed-3" / "manifest.json").read_text())
    assert manifest["resumed_from"] == status["checkpoint"]
    # a finished run is not retrained
    mtime = (run / "seed-3" / "model.zip").stat().st_mtime
    assert main(["train", "--resume", str(run)]) == 0
    assert (run / "seed-3" / "model.zip").stat().st_mtime == mtime
    # without --resume an unfinished folder is refused, a finished one left alone
    assert main(["train", "--config-file", str(config_file), "--seeds", "3",
                 "--out", str(run)]) == 0


@pytest.mark.slow
def test_run_folder_contents_and_policy_evaluation(tmp_path):
    config_file = _write_fast_config(tmp_path / "fast.yaml", 2048)
    assert main(["train", "--algo", "lyapunov-ppo", "--config-file", str(config_file),
                 "--seeds", "0-1", "--out", str(tmp_path / "run")]) == 0
    for seed in (0, 1):
        folder = tmp_path / "run" / f"seed-{seed}"
        config = json.loads((folder / "config.json").read_text())
        assert config["seed"] == seed and config["algo"] == "lyapunov-ppo"
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["versions"]["stable-baselines3"] and manifest["wall_time_s"] > 0
        assert any((folder / "tb").rglob("events.*"))
        assert list((folder / "checkpoints").glob("model_*.zip"))
        rows = list(csv.DictReader((folder / "evaluations.csv").open()))
        assert rows and 0.0 <= float(rows[-1]["decrease_rate"]) <= 1.0
        assert np.isfinite(float(_curve(folder)[-1]["lyapunov_multiplier"]))
    # evaluate the trained policies (pooled over both seeds) and render one
    assert main(["eval", "--controller", str(tmp_path / "run"), "--episodes", "2",
                 "--out", str(tmp_path / "ev")]) == 0
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["final_error_m"]["n"] == 4 and metrics["env_config"]["configuration"] == "E"
    assert main(["eval", "--controller", str(tmp_path / "run"), "--config", "4-6-E",
                 "--episodes", "1", "--out", str(tmp_path / "ev2")]) == 2
    assert main(["render", "--controller", str(tmp_path / "run" / "seed-0"),
                 "--out", str(tmp_path / "clip.png")]) == 0
    assert main(["plot", "curves", str(tmp_path / "run"), "--out",
                 str(tmp_path / "curves.png")]) == 0
    assert (tmp_path / "curves.png").stat().st_size > 10_000


@pytest.mark.slow(weight=24)
def test_short_training_moves_a_bad_stiffness_toward_better_gains(tmp_path):
    """From a deliberately bad start (a stiff, undamped hand: Kp_E 1209 N/m, Kd_E 2.5 N s/m,
    which rings and presses), 32k steps of PPO on E must soften the hand: the deterministic
    policy's mean Kp_E on held-out episodes falls below 0.95 of its start (measured over 8
    seeds on this machine: 0.58-0.87 of it)."""
    from avmc.evaluation.evaluate import evaluate
    from avmc.rl.policy import load_policy, policy_from_model
    from avmc.rl.train import train_run

    overrides = {"total_steps": 32768, "env": {"configuration": "E"}, "rollout_steps": 1024,
                 "eval_every": 10**9, "seed": 0, "initial_action": (0.9, -0.9),
                 "log_std_init": -1.0}  # the exploration of the 8-seed measurement
    config = build_config(overrides)
    untrained = build_model(config, make_vec_env(config, 0), tmp_path / "unused")

    def mean_stiffness(policy) -> float:
        result = evaluate(policy, {"configuration": "E"}, 10, seed=123)
        gains = np.concatenate([t.gains for t in result.traces])
        return float(np.exp(np.mean(np.log(gains[:, 0]))))

    before = mean_stiffness(policy_from_model(untrained, untrained.get_vec_normalize_env()))
    assert before == pytest.approx(1209, rel=0.01)
    train_run(tmp_path / "run", config)
    policy, _ = load_policy(tmp_path / "run")
    assert mean_stiffness(policy) < 0.95 * before


def test_a_trained_run_of_another_sb3_algorithm_loads_as_that_algorithm(tmp_path):
    """A bare SAC zip (no config.json) is opened as SAC, from the policy class it was saved
    with, and its VecNormalize beside it is used."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from avmc.envs.reach import ReachEnv
    from avmc.rl.run import TrainedRun

    venv = VecNormalize(DummyVecEnv([lambda: ReachEnv(configuration="E", episode_steps=20)]),
                        norm_reward=False)
    model = SAC("MlpPolicy", venv, learning_starts=10, buffer_size=200, batch_size=16,
                policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    model.learn(40)
    model.save(tmp_path / "sac.zip")
    venv.save(tmp_path / "vecnormalize.pkl")
    run = TrainedRun.open(tmp_path / "sac.zip")
    assert run.algo == "sac" and run.record == {} and run.env.configuration == "E"  # its size
    loaded, vec_normalize = run.load_model()
    assert isinstance(loaded, SAC) and vec_normalize is not None and not vec_normalize.training
    obs = ReachEnv(configuration="E").reset(seed=0)[0]
    np.testing.assert_allclose(run.policy(loaded, vec_normalize)(obs),
                               model.predict(venv.normalize_obs(obs), deterministic=True)[0],
                               atol=1e-6)
