"""Environment speed against raw MuJoCo, measured in one run on the same scene.

Prints, for every reading of the paper (``envs/readings.py``), ``raw mj_step: N steps/s``,
``env.step: N steps/s`` (the env from ``gymnasium.make``, random actions drawn beforehand,
resets included) and their ``ratio``. Raw ``mj_step`` runs on the same model and data from an
episode's start state with a zero command: the arm rests, nothing touches, the cheapest physics
the scene has, so the ratio is a conservative one. Then ``fixed-gain episode``: whole episodes
of constant gains (the hand-tuned ones) through ``run_episode``, compiled (envs/loop.py) and
stepped (the same policy without ``gain_law``: env.step from Python), in steps/s and against raw
``mj_step`` measured between them (medians of 5 rounds of 8 training scenarios each), the
default reading. Then ``own physics``: env.step against ``mj_step`` on the very states its
steps went through (each restored, with its command and the obstacles' force, and stepped;
restoring alone timed apart and taken off), the default reading: what the env adds to the
physics it runs, where the at-rest ratio above also counts that a moving arm's physics costs
more than a resting one's. Then ``native step`` against ``python step``: env.step in one
compiled call (``envs/loop.py``, calling MuJoCo through ``robot/native.py``) and the env's
Python composition of it (``scene.native = False``), on two envs taking turns in 40 rounds
(medians), the default reading. Usage:

    python benchmarks/env_speed.py [--steps 60000] [--nodes 4-6-E] [--reading NAME]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import mujoco
import numpy as np

import avmc
import avmc.robot.native
from avmc.envs.readings import READINGS, reading_settings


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


def measure(configuration: str, reading: str, steps: int) -> tuple[float, float]:
    """(raw mj_step rate, env.step rate) measured interleaved on one machine load."""
    env = gym.make(avmc.ENV_ID, configuration=configuration, **reading_settings(reading))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, env.action_space.shape[0]))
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
    return float(np.median(raw)), float(np.median(stepped))


def fixed_gain_episodes(configuration: str, rounds: int = 5) -> dict[str, float]:
    """Rates [steps/s] of hand-tuned episodes compiled and stepped, and of raw mj_step, each
    the median of ``rounds`` interleaved rounds of 8 training scenarios."""
    from avmc.envs.reach import ReachEnv
    from avmc.evaluation.episode import run_episode
    from avmc.evaluation.fixed_gains import constant_policy, hand_tuned_action
    from avmc.robot.scenario import sample_scenarios

    env = ReachEnv(configuration=configuration)
    scenarios = sample_scenarios(8, 0, "train", env.distribution)
    policy = constant_policy(hand_tuned_action(env.gain_box))
    routes = {"compiled": policy, "stepped": lambda obs: policy(obs)}

    def rate(route) -> float:
        start, steps = time.perf_counter(), 0
        for scenario in scenarios:
            steps += len(run_episode(env, route, scenario).reward)
        return steps / (time.perf_counter() - start)

    for route in routes.values():
        rate(route)  # warm-up
    rates: dict[str, list[float]] = {"compiled": [], "stepped": [], "raw": []}
    for _ in range(rounds):
        for name, route in routes.items():
            rates[name].append(rate(route))
        env.reset(options={"scenario": scenarios[0]})
        rates["raw"].append(raw_steps_per_s(env.scene.model, env.scene.data, 4800))
    return {name: float(np.median(r)) for name, r in rates.items()}


def own_physics(configuration: str, steps: int = 6000) -> tuple[float, float]:
    """(env.step rate, mj_step rate on the same states) [steps/s]: random actions, resets
    included; the physics replayed from each step's integration state (mjSTATE_INTEGRATION:
    time, qpos, qvel, act, warm start, ctrl, qfrc_applied, xfrc_applied, mocap)."""
    env = gym.make(avmc.ENV_ID, configuration=configuration)
    reach = env.unwrapped
    model, data = reach.scene.model, reach.scene.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    actions = np.random.default_rng(1).uniform(
        -1, 1, (steps, env.action_space.shape[0])).astype(np.float32)
    env_steps_per_s(env, actions[:600])  # warm-up
    rate = env_steps_per_s(env, actions)
    states = np.empty((steps, mujoco.mj_stateSize(model, spec)))
    env.reset(seed=0)
    for i, action in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(action)
        mujoco.mj_getState(model, data, states[i], spec)  # the next step's start, command in
        if terminated or truncated:
            env.reset()
    scratch = mujoco.MjData(model)
    start = time.perf_counter()
    for state in states:
        mujoco.mj_setState(model, scratch, state, spec)
    restoring = time.perf_counter() - start
    start = time.perf_counter()
    for state in states:
        mujoco.mj_setState(model, scratch, state, spec)
        mujoco.mj_step(model, scratch)
    physics = time.perf_counter() - start - restoring
    return rate, steps / physics


def native_against_python(configuration: str, rounds: int = 40, steps: int = 600
                          ) -> tuple[float, float]:
    """(native, python) env.step rates [steps/s]: medians of interleaved rounds."""
    envs = [gym.make(avmc.ENV_ID, configuration=configuration) for _ in range(2)]
    envs[1].unwrapped.scene.native = False
    actions = np.random.default_rng(0).uniform(
        -1, 1, size=(steps, envs[0].action_space.shape[0])).astype(np.float32)
    for env in envs:
        env_steps_per_s(env, actions)  # warm-up
    rates: list[list[float]] = [[], []]
    for _ in range(rounds):
        for env, rate in zip(envs, rates, strict=True):
            rate.append(env_steps_per_s(env, actions))
    return float(np.median(rates[0])), float(np.median(rates[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--nodes", "--config", dest="nodes", default="4-6-E")
    parser.add_argument("--reading", default=None, help="one reading (default: every one)")
    args = parser.parse_args()
    for reading in [args.reading] if args.reading else READINGS:
        raw_rate, env_rate = measure(args.nodes, reading, args.steps)
        print(f"[{reading}] raw mj_step: {raw_rate:.0f} steps/s")
        print(f"[{reading}] env.step: {env_rate:.0f} steps/s")
        print(f"[{reading}] ratio: {env_rate / raw_rate:.3f}")
    if avmc.robot.native.AVAILABLE:
        episodes = fixed_gain_episodes(args.nodes)
        for route in ("compiled", "stepped"):
            print(f"fixed-gain episode, {route}: {episodes[route]:.0f} steps/s "
                  f"(raw mj_step {episodes['raw']:.0f}: ratio "
                  f"{episodes[route] / episodes['raw']:.3f})")
        rate, physics = own_physics(args.nodes)
        print(f"own physics: env.step {rate:.0f} steps/s, mj_step on its states {physics:.0f} "
              f"steps/s: ratio {rate / physics:.3f}")
        native_rate, python_rate = native_against_python(args.nodes)
        print(f"native step: {native_rate:.0f} steps/s")
        print(f"python step: {python_rate:.0f} steps/s")
        print(f"native / python: {native_rate / python_rate:.2f}x")


if __name__ == "__main__":
    main()
