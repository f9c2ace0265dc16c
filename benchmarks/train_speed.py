"""Training throughput of both learners, measured side by side in one run on this machine.

For ``ppo``, ``lyapunov-ppo`` and ``lyapunov-ppo (energy)`` (end-to-end ``learn`` on 4-6-E with
the default training config; the last with the energy candidate) prints ``NAME [sb3]: N steps/s``
(SB3's own loops, ``learner: sb3``), ``NAME [fused]: N steps/s`` (rl/fused.py, the default) and
their ratio; ``env-only: N steps/s`` (the same vectorised envs with random actions, behind the
fused learner's LeanVecNormalize, and beside it behind SB3's VecNormalize, which ``learner:
sb3`` keeps) and each learner's end-to-end share of the first; and ``ceiling [sb3|fused]: N
steps/s`` (PPO with the same settings on a trivially cheap env of the same shapes: the
learner's own limit).

Every variant is warmed up first (one update: numba's and XLA's compilation are not counted),
then the variants take turns, ``--rounds`` times ``--steps / --rounds`` steps each, so that a
machine whose speed drifts (a shared 2-core VM drifts by 10-20 % within minutes) slows them all
alike; a rate is its variant's steps over its time in all rounds. Usage:

    python benchmarks/train_speed.py [--steps 40960] [--rounds 5] [--only ppo]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import gymnasium as gym
import numpy as np
from stable_baselines3.common.logger import Logger

from avmc.rl.config import build_config
from avmc.rl.policy import set_torch_threads
from avmc.rl.train import FreshInfoVecEnv, build_model, make_vec_env, normalizer

VARIANTS = {"ppo": {"algo": "ppo"}, "lyapunov-ppo": {"algo": "lyapunov-ppo"},
            "lyapunov-ppo (energy)": {"algo": "lyapunov-ppo",
                                      "lyapunov": {"candidate": "energy"}}}
LEARNERS = ("sb3", "fused")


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


def learner_runner(model):
    """A function that trains ``model`` on for n steps (warmed up by one update now)."""
    model.tensorboard_log = None
    model.set_logger(Logger(None, []))  # SB3's default makes a folder in the temp dir a learn()
    model.learn(total_timesteps=model.n_steps * model.n_envs)

    def run(steps: int) -> int:
        done = model.num_timesteps
        model.learn(total_timesteps=steps, reset_num_timesteps=False)
        return model.num_timesteps - done

    return run


def env_runner(venv, n_envs: int):
    venv.reset()
    rng = np.random.default_rng(0)

    def run(steps: int) -> int:
        actions = rng.uniform(-1, 1, (steps // n_envs, n_envs, 8)).astype(np.float32)
        for action in actions:
            venv.step(action)
        return actions.shape[0] * n_envs

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--only", choices=list(VARIANTS), action="append")
    args = parser.parse_args()
    set_torch_threads(1)
    names = args.only or list(VARIANTS)
    with TemporaryDirectory() as tmp:
        runners = {}
        for name in names:
            for learner in LEARNERS:
                config = build_config({**VARIANTS[name], "learner": learner})
                runners[f"{name} [{learner}]"] = learner_runner(
                    build_model(config, make_vec_env(config, 0), Path(tmp)))
        for learner in LEARNERS:
            config = build_config({"learner": learner})
            runners[f"env-only [{learner}]"] = env_runner(make_vec_env(config, 0), config.n_envs)
        for learner in LEARNERS:
            config = build_config({"learner": learner})
            cheap = normalizer(config)(FreshInfoVecEnv([CheapEnv for _ in range(config.n_envs)]))
            runners[f"ceiling [{learner}]"] = learner_runner(build_model(config, cheap, Path(tmp)))

        steps, seconds = dict.fromkeys(runners, 0), dict.fromkeys(runners, 0.0)
        chunk = max(args.steps // args.rounds, config.rollout_steps)
        for _ in range(args.rounds):
            for key, run in runners.items():
                start = time.perf_counter()
                steps[key] += run(chunk)
                seconds[key] += time.perf_counter() - start
    rate = {key: steps[key] / seconds[key] for key in runners}
    for name in [*names, "ceiling"]:
        sb3, fused = rate[f"{name} [sb3]"], rate[f"{name} [fused]"]
        print(f"{name} [sb3]: {sb3:.0f} steps/s")
        print(f"{name} [fused]: {fused:.0f} steps/s ({fused / sb3:.2f}x)")
    sb3_env, env = rate["env-only [sb3]"], rate["env-only [fused]"]
    print(f"env-only: {env:.0f} steps/s (with SB3's VecNormalize: {sb3_env:.0f}, "
          f"{env / sb3_env:.2f}x)")
    for name in names:
        shares = " ".join(f"{learner} {rate[f'{name} [{learner}]'] / env:.2f}"
                          for learner in LEARNERS)
        print(f"  {name}, share of env-only: {shares}")


if __name__ == "__main__":
    main()
