"""A Guidance as part of the observation: the training distribution of a conditioned policy.

A *conditioned* policy reads the Guidance (eq. 10's z = Enc(T), through the advisor) as seven
numbers appended to eq. 5's observation, so that one policy serves every task text:

=====  ======================  ==============================================================
index  feature                 value in [-1, 1]
=====  ======================  ==============================================================
0..2   lambda of rigid,        2 lambda / 0.5 - 1 (``WEIGHT_BOUNDS``); an absent label's is -1
       unsafe, inefficient
3      K* (stiffness_n_per_m)  log-scaled over ``THRESHOLD_BOUNDS``
4      v* (speed_m_s)          log-scaled
5      F* (force_n)            log-scaled
6      t* (time_s)             linear over [0, 2.5] s
=====  ======================  ==============================================================

:class:`GuidanceDistribution` is what training episodes draw from: the task's priorities on
the simplex (Dirichlet), turned into Stage 1's Guidance by the offline advisor's own map
(:func:`~avmc.llm.advisors.first_stage_terms`), with limits a text could state ("at most 5 N",
"within 0.4 s", "no stiffer than 150 N/m") drawn too, and a share of episodes under eq. 9 alone
(every lambda 0). :class:`ConditionedReward` draws one per episode, shapes the reward with it
(eq. 11) and appends its features to the observation.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from avmc.llm.guidance import (
    LABELS,
    THRESHOLD_BOUNDS,
    WEIGHT_BOUNDS,
    Guidance,
    clamp_guidance,
)
from avmc.llm.shaping import ShapedReward, prior_action_bounds

__all__ = ["ConditionedReward", "eq9_guidance", "GUIDANCE_FEATURES", "guidance_features",
           "GuidanceDistribution", "neutral_guidance", "PRIORITIES", "priority_guidance"]

GUIDANCE_FEATURES = ("lambda_rigid", "lambda_unsafe", "lambda_inefficient", "stiffness_n_per_m",
                     "speed_m_s", "force_n", "time_s")
PRIORITIES = ("safety", "compliance", "efficiency")
# a separate stream per env: the Guidance drawn does not move the env's scenarios
GUIDANCE_STREAM = 0x6775_6964


def guidance_features(guidance: Guidance) -> np.ndarray:
    """The seven numbers a conditioned policy reads (the module's table), float32."""
    low, high = WEIGHT_BOUNDS
    weights = [guidance.weights.get(label, 0.0) if guidance.labels.get(label) else 0.0
               for label in LABELS]
    features = [2.0 * (min(max(w, low), high) - low) / (high - low) - 1.0 for w in weights]
    t = guidance.thresholds
    for name in ("stiffness_n_per_m", "speed_m_s", "force_n"):
        lo, hi = THRESHOLD_BOUNDS[name]
        value = min(max(getattr(t, name), lo), hi)
        features.append(2.0 * math.log(value / lo) / math.log(hi / lo) - 1.0)
    lo, hi = THRESHOLD_BOUNDS["time_s"]
    features.append(2.0 * (min(max(t.time_s, lo), hi) - lo) / (hi - lo) - 1.0)
    return np.asarray(features, dtype=np.float32)


def eq9_guidance() -> Guidance:
    """eq. 9 alone: no label, every lambda 0."""
    return Guidance(rationale="eq. 9 alone (no shaping)")


def priority_guidance(priorities: dict[str, float], stated: dict[str, float] | None = None,
                      source: str = "user") -> Guidance:
    """Stage 1's Guidance for ``priorities`` and stated thresholds (SI, by Thresholds field),
    as the offline advisor gives it for a text read so, clamped into the bounds."""
    from avmc.llm.advisors import first_stage_terms

    total = sum(priorities.get(c, 0.0) for c in PRIORITIES)
    cues = {c: priorities.get(c, 0.0) / total for c in PRIORITIES}
    thresholds, weights = first_stage_terms(cues, dict(stated or {}))
    guidance = Guidance(labels=dict.fromkeys(LABELS, True), weights=weights,
                        thresholds=thresholds, priorities=cues, priority_source=source,
                        rationale="priorities " + ", ".join(f"{c} {v:.2f}" for c, v in
                                                            cues.items()))
    return clamp_guidance(guidance, {})[0]


def neutral_guidance() -> Guidance:
    """Equal priorities, nothing stated: what the advisor gives a text it cannot read."""
    return priority_guidance(dict.fromkeys(PRIORITIES, 1.0), source="neutral")


class GuidanceDistribution(BaseModel):
    """What a conditioned policy's training episodes draw their Guidance from."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # Dirichlet concentration of the priorities (1: uniform on the simplex; below 1 more of the
    # texts that put one priority first)
    concentration: float = Field(0.7, gt=0)
    eq9_share: float = Field(0.1, ge=0, le=1)  # episodes under eq. 9 alone
    # the chance that an episode's text states each limit, and the ranges they are drawn from
    # (log-uniform)
    stated_share: float = Field(0.25, ge=0, le=1)
    force_limit_n: tuple[float, float] = (2.0, 40.0)
    time_limit_s: tuple[float, float] = (0.3, 1.5)
    stiffness_limit_n_per_m: tuple[float, float] = (60.0, 600.0)

    @model_validator(mode="after")
    def _ranges_in_bounds(self) -> GuidanceDistribution:
        for name, (low, high) in self._ranges().items():
            lo, hi = THRESHOLD_BOUNDS[name]
            if not (lo <= low <= high <= hi and low > 0):
                raise ValueError(f"the stated {name} range [{low}, {high}] must lie in "
                                 f"({lo}, {hi}] and be increasing")
        return self

    def _ranges(self) -> dict[str, tuple[float, float]]:
        return {"force_n": self.force_limit_n, "time_s": self.time_limit_s,
                "stiffness_n_per_m": self.stiffness_limit_n_per_m}

    def sample(self, rng: np.random.Generator) -> Guidance:
        """One episode's Guidance."""
        if rng.random() < self.eq9_share:
            return eq9_guidance()
        weights = rng.dirichlet(np.full(len(PRIORITIES), self.concentration))
        stated = {}
        for name, (low, high) in self._ranges().items():
            if rng.random() < self.stated_share:
                stated[name] = float(math.exp(rng.uniform(math.log(low), math.log(high))))
        return priority_guidance(dict(zip(PRIORITIES, weights.tolist(), strict=True)), stated,
                                 source="task")


class ConditionedReward(ShapedReward):
    """ReachEnv under a Guidance drawn each episode (eq. 11), its features appended to the
    observation (``GUIDANCE_FEATURES``, after eq. 5's and the env's extras).

    ``reset(options={"guidance": g})`` plays ``g`` instead of a draw; ``fixed``: every
    episode plays that Guidance (a conditioned policy fine-tuned for one text, ``avmc refine
    --start RUN``). :meth:`state` and :meth:`restore` carry the stream and the Guidance in
    flight through a checkpoint.
    """

    def __init__(self, env: gym.Env, distribution: GuidanceDistribution,
                 fixed: Guidance | None = None) -> None:
        super().__init__(env, neutral_guidance() if fixed is None else fixed)
        self.distribution = distribution
        self.fixed = fixed
        self.rng = np.random.default_rng(GUIDANCE_STREAM)
        self._set(self.guidance)
        space = env.observation_space
        n = len(GUIDANCE_FEATURES)
        self.observation_space = gym.spaces.Box(
            np.concatenate([space.low, -np.ones(n)]).astype(space.dtype),
            np.concatenate([space.high, np.ones(n)]).astype(space.dtype), dtype=space.dtype)

    def _set(self, guidance: Guidance) -> None:
        self.guidance = guidance
        self._features = guidance_features(guidance)
        self.set_action_bounds(*prior_action_bounds(guidance, self._box))  # its priors

    def _with_features(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([obs, self._features.astype(obs.dtype)])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        if seed is not None:
            self.rng = np.random.default_rng([seed, GUIDANCE_STREAM])
        given = options.pop("guidance", None)
        if given is None:
            given = self.fixed if self.fixed is not None else self.distribution.sample(self.rng)
        self._set(given)
        obs, info = self.env.reset(seed=seed, options=options or None)
        return self._with_features(obs), info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = super().step(action)
        return self._with_features(obs), reward, terminated, truncated, info

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state,
                "guidance": self.guidance.model_dump(mode="json")}

    def restore(self, state: dict) -> None:
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        self._set(Guidance(**state["guidance"]))
