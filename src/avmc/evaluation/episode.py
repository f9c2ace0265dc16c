"""The episode loop: one deterministic episode of a policy in a ReachEnv, recorded step by step.

Everything that plays an episode (evaluation, rendering, the advisor's feedback, certificate
checks) goes through :func:`run_episode`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from avmc.envs.reach import ReachEnv
from avmc.envs.reward import RECORDED_TERMS
from avmc.robot.scenario import Scenario

__all__ = ["REWARD_TERMS", "EpisodeTrace", "Policy", "run_episode"]

# observation -> action in [-1, 1]^n. A policy with a memory (sb3-contrib's RecurrentPPO) also
# has a ``reset()`` method, which :func:`run_episode` calls before each episode. One that is a
# gain law of the observation (constant gains, experiments/schedules.py's laws) has
# ``gain_law(layout) -> (coefficients, feature codes)`` (envs/loop.py): its episodes run compiled.
Policy = Callable[[np.ndarray], np.ndarray]
# the terms of eq. 9 an episode records, under both torque readings (envs/reward.py)
REWARD_TERMS = RECORDED_TERMS


@dataclass
class EpisodeTrace:
    """Per-step arrays of one episode (T steps; T < episode_steps if it ended early)."""

    time_s: np.ndarray  # (T,)
    error_m: np.ndarray  # (T,) end-effector error after each step
    force_rep_n: np.ndarray  # (T,) F_rep after each step
    reward: np.ndarray  # (T,) the env's reward (eq. 9)
    reward_terms: np.ndarray  # (T, 4) error, torque (total), torque (task), force terms of eq. 9
    gains: np.ndarray  # (T, n_action) Kp..., Kd..., alpha, beta in SI units
    torque_nm: np.ndarray  # (T, nv) tau, eq. 4
    unstable: bool  # ended by an unstable simulation or an invalid action
    observations: np.ndarray  # (T + 1, obs_dim) from the reset on (not saved to traces.npz)
    tank_energy_j: np.ndarray | None = None  # (T,) with the passivity filter on
    filter_active: np.ndarray | None = None  # (T,) 1 where the filter changed the gains
    refused_energy_j: np.ndarray | None = None  # (T,)
    frames: list[np.ndarray] = field(default_factory=list)  # rendered images, if asked for
    # the steps whose error is to a new target (the dynamic family's jumps; empty: none)
    segment_starts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


def run_episode(env: ReachEnv, policy: Policy, scenario: Scenario,
                frame_every: int | None = None) -> EpisodeTrace:
    """Play ``scenario`` with ``policy`` until the env truncates or terminates.

    ``frame_every``: also render a frame after the reset and every that many steps (the env
    must have ``render_mode="rgb_array"``). A gain law (``policy.gain_law``) with finite
    coefficients plays in compiled calls (:meth:`ReachEnv.play_law`) where the env allows
    (:attr:`ReachEnv.runs_compiled`): the same episode, bit for bit.
    """
    obs, _ = env.reset(options={"scenario": scenario})
    law = getattr(policy, "gain_law", None)
    if law is not None and not frame_every and env.runs_compiled:
        coefficients, codes = law(env.layout)
        if np.all(np.isfinite(coefficients)):
            return _compiled_episode(env, coefficients, codes)
    if (reset := getattr(policy, "reset", None)) is not None:
        reset()  # a recurrent policy's memory starts afresh with the episode
    steps = env.max_episode_steps
    error, force, reward = np.full(steps, np.nan), np.zeros(steps), np.zeros(steps)
    terms = np.zeros((steps, len(REWARD_TERMS)))
    gains = np.full((steps, env.gain_box.action_dim), np.nan)
    torque = np.zeros((steps, env.scene.model.nv))
    filtered = env.tank is not None
    tank, active, refused = np.zeros(steps), np.zeros(steps), np.zeros(steps)
    observations = np.zeros((steps + 1, obs.shape[0]), dtype=obs.dtype)
    observations[0] = obs
    frames = [env.render()] if frame_every else []
    unstable = False
    jumps: list[int] = []
    t = 0
    for t in range(steps):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        observations[t + 1] = obs
        error[t], force[t], reward[t] = info["error_m"], info["force_rep_n"], r
        terms[t] = [info[term] for term in REWARD_TERMS]
        if (values := env.last_gain_values) is not None:
            gains[t] = values
        torque[t] = env.last_torque_nm
        if "target_jumped" in info:
            jumps.append(t)
        if filtered and "tank_energy_j" in info:
            tank[t], active[t] = info["tank_energy_j"], info["filter_active"]
            refused[t] = info["filter_refused_j"]
        if frame_every and t % frame_every == frame_every - 1:
            frames.append(env.render())
        if terminated or truncated:
            unstable = bool(info.get("unstable") or info.get("invalid_action"))
            break
    n = t + 1
    time_s = env.step_s * np.arange(1, n + 1)
    filter_arrays = (tank[:n], active[:n], refused[:n]) if filtered else (None, None, None)
    return EpisodeTrace(time_s, error[:n], force[:n], reward[:n], terms[:n], gains[:n],
                        torque[:n], unstable, observations[: n + 1], *filter_arrays,
                        frames=frames, segment_starts=np.array(jumps, dtype=int))


def _compiled_episode(env: ReachEnv, coefficients: np.ndarray, codes: np.ndarray
                      ) -> EpisodeTrace:
    """:func:`run_episode` for a gain law, through :meth:`ReachEnv.play_law`."""
    arrays, unstable, jumps = env.play_law(coefficients, codes)
    observations, error, force, reward, terms, gains, torque = arrays
    n = len(reward)
    return EpisodeTrace(env.step_s * np.arange(1, n + 1), error, force, reward, terms, gains,
                        torque, unstable, observations, segment_starts=np.array(jumps, dtype=int))
