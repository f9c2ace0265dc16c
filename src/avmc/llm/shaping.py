"""Reward shaping from a Guidance (eq. 11) and gain priors as a narrower action box.

R^LLM_t = R_t - sum over present labels of lambda_label * 1{predicate_label(t)}, with fixed
step-level predicates whose thresholds the Guidance sets:

* rigid:       Kp_E >= K*, or |v_E| >= v* while within the success radius (ringing at the target);
* unsafe:      F_rep >= F*;
* inefficient: the error is still >= 0.12 m at t >= t*.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from avmc.control.gains import GainBox
from avmc.envs.observation import ObservationLayout
from avmc.evaluation.episode import EpisodeTrace
from avmc.evaluation.metrics import SUCCESS_RADIUS_M
from avmc.llm.guidance import LABELS, Guidance, Thresholds

__all__ = ["clip_to_priors", "episode_penalty", "gain_limits", "predicate_counts",
           "predicate_inputs", "predicates", "prior_action_bounds", "ShapedReward",
           "shaping_penalty"]


def predicates(
    stiffness_e_n_per_m: float,
    speed_e_m_s: float,
    error_m: float,
    force_rep_n: float,
    time_s: float,
    thresholds: Thresholds,
) -> dict[str, bool]:
    """The label predicates of one step."""
    return {
        "rigid": bool(stiffness_e_n_per_m >= thresholds.stiffness_n_per_m
                      or (error_m < SUCCESS_RADIUS_M and speed_e_m_s >= thresholds.speed_m_s)),
        "unsafe": bool(force_rep_n >= thresholds.force_n),
        "inefficient": bool(time_s >= thresholds.time_s and error_m >= SUCCESS_RADIUS_M),
    }


def shaping_penalty(indicators: dict[str, bool], guidance: Guidance) -> dict[str, float]:
    """lambda_label * 1{predicate} for each present label (eq. 11); 0 for absent ones."""
    return {label: (guidance.weights[label] if guidance.labels[label] and indicators[label]
                    else 0.0) for label in LABELS}


def episode_penalty(trace: EpisodeTrace, guidance: Guidance, n_nodes: int) -> float:
    """Sum over an episode of eq. 11's penalties, from its trace: what :class:`ShapedReward`
    subtracts from the eq. 9 return (a test holds the two equal). With ``control_every`` > 1 the
    wrapper judges once per env step, as here."""
    inputs = predicate_inputs(trace, n_nodes)
    if len(inputs[0]) == 0:
        return 0.0
    counts = predicate_counts(*inputs, guidance.thresholds)
    return float(sum(guidance.weights[label] * counts[label]
                     for label in LABELS if guidance.labels[label]))


def predicate_inputs(trace: EpisodeTrace, n_nodes: int) -> tuple[np.ndarray, ...]:
    """(Kp_E, |v_E|, error, F_rep, t) of the steps of an episode that the shaping judges: every
    step but an aborted last one (the wrapper skips it)."""
    steps = len(trace.reward)
    if trace.unstable:
        steps -= 1
    steps = max(steps, 0)
    layout = ObservationLayout(n_nodes)
    velocity = trace.observations[1 : steps + 1, layout.velocity(layout.end_effector)]
    return (trace.gains[:steps, n_nodes - 1], np.linalg.norm(velocity, axis=1),
            trace.error_m[:steps], trace.force_rep_n[:steps], trace.time_s[:steps])


def predicate_counts(stiffness_e_n_per_m, speed_e_m_s, error_m, force_rep_n, time_s,
                     thresholds: Thresholds) -> dict[str, np.ndarray]:
    """How many steps each label's predicate fires on, counted along the last axis of arrays of
    any leading shape (many episodes at once; a NaN step fires none): :func:`predicates`
    vectorised, what :func:`episode_penalty` and the conditioned policy's start count."""
    error = np.asarray(error_m)
    fires = {
        "rigid": (np.asarray(stiffness_e_n_per_m) >= thresholds.stiffness_n_per_m)
                 | ((error < SUCCESS_RADIUS_M) & (np.asarray(speed_e_m_s) >= thresholds.speed_m_s)),
        "unsafe": np.asarray(force_rep_n) >= thresholds.force_n,
        "inefficient": (np.asarray(time_s) >= thresholds.time_s) & (error >= SUCCESS_RADIUS_M),
    }
    return {label: np.count_nonzero(fires[label], axis=-1) for label in LABELS}


def gain_limits(box: GainBox) -> dict[str, tuple[float, float]]:
    """The hard limits that priors may only narrow."""
    return {"stiffness_n_per_m": box.stiffness_range_n_per_m,
            "damping_n_s_per_m": box.damping_range_n_s_per_m}


def prior_action_bounds(guidance: Guidance | None, box: GainBox) -> tuple[np.ndarray, np.ndarray]:
    """The action box [low, high] within [-1, 1] that the gain priors allow."""
    low, high = -np.ones(box.action_dim), np.ones(box.action_dim)
    if guidance is None:
        return low, high
    k = box.configuration.n_nodes
    for offset, prior in ((0, guidance.gain_priors.stiffness_n_per_m),
                          (k, guidance.gain_priors.damping_n_s_per_m)):
        if prior is None:
            continue
        for bound, target in ((prior[0], low), (prior[1], high)):
            values = box.low.copy()
            values[offset : offset + k] = bound
            target[offset : offset + k] = box.to_action(box.split(values))[offset : offset + k]
    return low, high


def clip_to_priors(policy, low: np.ndarray, high: np.ndarray):
    """A policy whose actions are clipped into the prior box (and reset with ``policy``, if
    it has a memory)."""

    def clipped(obs: np.ndarray) -> np.ndarray:
        return np.clip(policy(obs), low, high)

    if hasattr(policy, "reset"):
        clipped.reset = policy.reset
    return clipped


class ShapedReward(gym.Wrapper):
    """ReachEnv with the Guidance's shaping (eq. 11) and its gain priors.

    The policy's action is clipped into the prior box before the controller sees it (PPO keeps
    the raw action). ``info`` gets ``shaping_<label>`` (the indicator) and ``penalty_<label>``.
    """

    def __init__(self, env: gym.Env, guidance: Guidance) -> None:
        super().__init__(env)
        self.guidance = guidance
        reach = env.unwrapped
        self._box = reach.gain_box
        self._low, self._high = prior_action_bounds(guidance, self._box)
        self._timestep_s = reach.scene.timestep_s

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        action = np.asarray(action)
        if np.all(np.isfinite(action)):  # a NaN action is the env's to flag
            action = np.clip(action, self._low, self._high)
        obs, reward, terminated, truncated, info = self.env.step(action)
        reach = self.env.unwrapped
        if reach.last_gains is None or info.get("unstable") or info.get("invalid_action"):
            return obs, reward, terminated, truncated, info
        indicators = predicates(
            float(reach.last_gains.stiffness_n_per_m[-1]),
            float(np.linalg.norm(reach.nodes.velocity_m_s[-1])),
            info["error_m"], info["force_rep_n"],
            reach.elapsed_steps * self._timestep_s, self.guidance.thresholds,
        )
        penalties = shaping_penalty(indicators, self.guidance)
        for label in LABELS:
            info[f"shaping_{label}"] = indicators[label]
            info[f"penalty_{label}"] = -penalties[label]
        return obs, reward - sum(penalties.values()), terminated, truncated, info
