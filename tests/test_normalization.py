"""LeanVecNormalize (rl/normalization.py): SB3's VecNormalize's numbers, bit for bit."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecNormalize

from avmc.rl.config import build_config
from avmc.rl.normalization import LeanVecNormalize
from avmc.rl.train import FreshInfoVecEnv, build_model, make_vec_env, normalizer


class NoisyEnv(gym.Env):
    """Observations and rewards over many magnitudes; episodes that end by termination and
    by truncation at random lengths."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        scale = 10.0 ** self.np_random.integers(-4, 4, 7)
        return (self.np_random.standard_normal(7) * scale + 3.0).astype(np.float32)

    def step(self, action):
        self.t += 1
        reward = float(self.np_random.standard_normal() * 10.0 ** self.np_random.integers(-3, 3))
        end = self.np_random.random()
        return self._obs(), reward, bool(end < 0.02), bool(0.02 <= end < 0.05), {}


class NoisyEnv64(NoisyEnv):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (7,), np.float64)

    def _obs(self):
        return super()._obs().astype(np.float64) * (1.0 + 1e-9)


def _stacks(n_envs: int, env=NoisyEnv, **settings):
    def venv():
        envs = FreshInfoVecEnv([env for _ in range(n_envs)])
        envs.seed(7)
        return envs

    return VecNormalize(venv(), **settings), LeanVecNormalize(venv(), **settings)


def _assert_same_state(sb3: VecNormalize, lean: VecNormalize) -> None:
    pairs = [(sb3.ret_rms, lean.ret_rms)]
    if sb3.norm_obs:
        pairs.append((sb3.obs_rms, lean.obs_rms))
    for a, b in pairs:
        assert np.array_equal(a.mean, b.mean) and np.array_equal(a.var, b.var)
        assert a.count == b.count
    assert np.array_equal(sb3.returns, lean.returns)


# 3: NumPy sums the returns in turn; 8 and 13: in eight interleaved sums; 130: SB3's own path
@pytest.mark.parametrize(("n_envs", "settings"), [
    *[(n, s) for n in (3, 8, 13)
      for s in ({}, {"norm_reward": False}, {"norm_obs": False},
                {"clip_obs": 0.5, "clip_reward": 0.1, "gamma": 0.9})],
    (8, {"env": NoisyEnv64}), (130, {})])
def test_lean_steps_return_sb3s_numbers_bit_for_bit(n_envs, settings):
    sb3, lean = _stacks(n_envs, **settings)
    assert np.array_equal(sb3.reset(), lean.reset())
    rng = np.random.default_rng(0)
    ended = 0
    steps = 300 if n_envs < 100 else 60
    for step in range(steps):
        if step == 2 * steps // 3:  # frozen statistics, as in an evaluation
            sb3.training = lean.training = False
        actions = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
        obs_a, rew_a, done_a, info_a = sb3.step(actions)
        obs_b, rew_b, done_b, info_b = lean.step(actions)
        assert obs_a.dtype == obs_b.dtype == np.float32 and np.array_equal(obs_a, obs_b)
        assert rew_a.dtype == rew_b.dtype == np.float32 and np.array_equal(rew_a, rew_b)
        assert np.array_equal(done_a, done_b)
        for a, b in zip(info_a, info_b, strict=True):
            if "terminal_observation" in a:
                ended += 1
                assert np.array_equal(a["terminal_observation"], b["terminal_observation"])
        _assert_same_state(sb3, lean)
        assert np.array_equal(lean.get_original_obs(), sb3.get_original_obs())
    assert ended > 0


def test_lean_saves_a_plain_vecnormalize_and_loads_any(tmp_path):
    sb3, lean = _stacks(4)
    lean.reset()
    for _ in range(20):
        lean.step(np.zeros((4, 2), np.float32))
    lean.save(tmp_path / "lean.pkl")
    with open(tmp_path / "lean.pkl", "rb") as f:
        assert type(pickle.load(f)) is VecNormalize  # readable without avmc's class
    plain = VecNormalize.load(tmp_path / "lean.pkl", sb3.venv)
    again = LeanVecNormalize.load(tmp_path / "lean.pkl", FreshInfoVecEnv([NoisyEnv] * 4))
    assert type(again) is LeanVecNormalize
    _assert_same_state(plain, again)
    assert np.array_equal(plain.obs_rms.mean, lean.obs_rms.mean)
    assert again.clip_obs == lean.clip_obs and again.gamma == lean.gamma


def test_the_fused_learner_normalises_with_lean_and_sb3s_learner_with_sb3s():
    assert normalizer(build_config({})) is LeanVecNormalize
    assert type(make_vec_env(build_config({"n_envs": 2}), 0)) is LeanVecNormalize
    assert normalizer(build_config({"learner": "sb3"})) is VecNormalize


@pytest.mark.slow(weight=6)
def test_training_behind_lean_is_training_behind_sb3s_bit_for_bit(tmp_path):
    """Two rollouts and updates of the fused learner on the arm: the same policy either way."""
    config = build_config({"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 2,
                           "env": {"configuration": "E", "episode_steps": 100}})
    policies = []
    for kind in ("lean", "sb3"):
        venv = make_vec_env(config, 0)  # a LeanVecNormalize
        if kind == "sb3":  # the same envs behind SB3's own class
            plain = VecNormalize.__new__(VecNormalize)
            plain.__dict__.update(venv.__dict__, class_attributes={})
            venv = plain
        model = build_model(config, venv, tmp_path)
        model.tensorboard_log = None
        model.learn(1024)
        policies.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        policies[-1]["_stats"] = venv.obs_rms.mean.copy(), venv.ret_rms.var
    lean, sb3 = policies
    for key in lean:
        if key != "_stats":
            assert bool((lean[key] == sb3[key]).all()), key
    assert np.array_equal(lean["_stats"][0], sb3["_stats"][0])
    assert lean["_stats"][1] == sb3["_stats"][1]
