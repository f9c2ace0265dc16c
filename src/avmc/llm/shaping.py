"""Reward shaping from a Guidance (eq. 11) and gain priors as a narrower action box.

R^LLM_t = R_t - sum over present labels of lambda_label * 1{predicate_label(t)}, with fixed
step-level predicates whose thresholds the Guidance sets:

* rigid:       Kp_E >= K*, or |v_E| >= v* while within the success radius (ringing at the target);
* unsafe:      F_rep >= F*;
* inefficient: the error is still >= 0.12 m at t >= t*.
"""

from __future__ import annotations

import math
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
    A step is :func:`predicates` and :func:`shaping_penalty` with the Guidance's tables read
    once (a test holds the two equal, bit for bit): through the functions' dicts and NumPy's
    ``clip`` and ``norm`` on small vectors it cost more than the physics step (54 us a step
    beside the env's 24; ~32 now).
    """

    def __init__(self, env: gym.Env, guidance: Guidance) -> None:
        super().__init__(env)
        reach = env.unwrapped
        self._reach = reach
        self._box = reach.gain_box
        self.guidance = guidance
        self.set_action_bounds(*prior_action_bounds(guidance, self._box))
        self._timestep_s = reach.scene.timestep_s

    def set_action_bounds(self, low: np.ndarray, high: np.ndarray) -> None:
        """The prior box [low, high] within [-1, 1] the actions are clipped into."""
        self._low, self._high = low, high
        self._narrowed = bool(np.any(low > -1.0) or np.any(high < 1.0))

    @property
    def guidance(self) -> Guidance:
        return self._guidance

    @guidance.setter
    def guidance(self, guidance: Guidance) -> None:
        self._guidance = guidance
        t = guidance.thresholds
        self._thresholds = (t.stiffness_n_per_m, t.speed_m_s, t.force_n, t.time_s)
        # (info key of the indicator, of the penalty, lambda if the label is present else 0)
        self._labels = [(f"shaping_{label}", f"penalty_{label}",
                         guidance.weights[label] if guidance.labels[label] else 0.0)
                        for label in LABELS]

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        if self._narrowed:  # else the env's own clip to [-1, 1] is the whole of it
            action = np.asarray(action)
            if np.isfinite(action).all():  # a NaN action is the env's to flag
                action = np.minimum(np.maximum(action, self._low), self._high)  # = np.clip
        obs, reward, terminated, truncated, info = self.env.step(action)
        reach = self._reach
        gains = reach.last_gains
        if gains is None or info.get("unstable") or info.get("invalid_action"):
            return obs, reward, terminated, truncated, info
        stiffness_bar, speed_bar, force_bar, time_bar = self._thresholds  # K*, v*, F*, t*
        error = info["error_m"]
        # predicates(), in its order; |v_E| (np.linalg.norm's sqrt(v . v)) only where it counts
        rigid = float(gains.stiffness_n_per_m[-1]) >= stiffness_bar
        if not rigid and error < SUCCESS_RADIUS_M:
            velocity = reach.nodes.velocity_m_s[-1]
            rigid = math.sqrt(velocity.dot(velocity)) >= speed_bar
        fired = (bool(rigid), bool(info["force_rep_n"] >= force_bar),
                 bool(reach.elapsed_steps * self._timestep_s >= time_bar
                      and error >= SUCCESS_RADIUS_M))
        total = 0
        for (shaping_key, penalty_key, weight), on in zip(self._labels, fired, strict=True):
            penalty = weight if on else 0.0
            info[shaping_key] = on
            info[penalty_key] = -penalty
            total += penalty
        return obs, reward - total, terminated, truncated, info
