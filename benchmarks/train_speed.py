"""Training throughput, measured in one run on this machine.

Prints ``ppo: N steps/s``, ``lyapunov-ppo: N steps/s`` and ``lyapunov-ppo (energy): N steps/s``
(end-to-end ``learn`` on 4-6-E with the default training config; the last with the energy
candidate), ``env-only: N steps/s`` (the same vectorised envs with random actions)
and ``ceiling: N steps/s`` (SB3 PPO with the same settings on a trivially cheap env of the same
shapes: the learner's limit here). Usage:

    python benchmarks/train_speed.py [--steps 40960]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from avmc.rl.config import build_config
from avmc.rl.train import build_model, make_vec_env


class CheapEnv(gym.Env):
    """Observation and action spaces of 4-6-E; steps cost nothing."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (30,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(30, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(30, np.float32), -float(action @ action), False, self.t >= 600, {}


def learn_rate(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return model.num_timesteps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960)
    args = parser.parse_args()
    rates = {}
    with TemporaryDirectory() as tmp:
        variants = {"ppo": {"algo": "ppo"}, "lyapunov-ppo": {"algo": "lyapunov-ppo"},
                    "lyapunov-ppo (energy)": {"algo": "lyapunov-ppo",
                                              "lyapunov": {"candidate": "energy"}}}
        for name, overrides in variants.items():
            config = build_config(overrides)
            th.set_num_threads(config.torch_threads)
            model = build_model(config, make_vec_env(config, 0), Path(tmp))
            model.tensorboard_log = None
            rates[name] = learn_rate(model, args.steps)

        config = build_config({})
        venv = make_vec_env(config, 0)
        venv.reset()
        actions = np.random.default_rng(0).uniform(-1, 1, (args.steps // config.n_envs,
                                                          config.n_envs, 8)).astype(np.float32)
        start = time.perf_counter()
        for action in actions:
            venv.step(action)
        rates["env-only"] = actions.shape[0] * config.n_envs / (time.perf_counter() - start)

        cheap = VecNormalize(DummyVecEnv([CheapEnv for _ in range(config.n_envs)]))
        model = build_model(config, cheap, Path(tmp))
        model.tensorboard_log = None
        rates["ceiling"] = learn_rate(model, args.steps)
    for name in rates:
        print(f"{name}: {rates[name]:.0f} steps/s")


if __name__ == "__main__":
    main()
