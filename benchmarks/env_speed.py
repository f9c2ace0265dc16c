"""Environment speed against raw MuJoCo, measured in one run on the same scene.

Prints ``raw mj_step: N steps/s``, ``env.step: N steps/s`` (the env from ``gymnasium.make``, random
actions drawn beforehand, resets included) and their ``ratio``. Raw ``mj_step`` runs on the same
model and data from an episode's start state with a zero command: the arm rests, nothing touches,
the cheapest physics the scene has, so the ratio is a conservative one. Usage:

    python benchmarks/env_speed.py [--steps 60000] [--config 4-6-E]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import mujoco
import numpy as np

import avmc


def raw_steps_per_s(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - start)


def env_steps_per_s(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--config", default="4-6-E")
    args = parser.parse_args()

    env = gym.make(avmc.ENV_ID, configuration=args.config)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(args.steps, env.action_space.shape[0]))
    actions = actions.astype(np.float32)
    env_steps_per_s(env, actions[:1000])  # warm-up: numba kernels, caches
    scene = env.unwrapped.scene
    raw_steps_per_s(scene.model, scene.data, 1000)

    # interleave the two measurements so that both see the same machine load
    raw, stepped = [], []
    for chunk in np.array_split(actions, 3):
        env.reset(seed=0)
        raw.append(raw_steps_per_s(scene.model, scene.data, len(chunk)))
        stepped.append(env_steps_per_s(env, chunk))
    raw_rate, env_rate = float(np.median(raw)), float(np.median(stepped))
    print(f"raw mj_step: {raw_rate:.0f} steps/s")
    print(f"env.step: {env_rate:.0f} steps/s")
    print(f"ratio: {env_rate / raw_rate:.3f}")


if __name__ == "__main__":
    main()
