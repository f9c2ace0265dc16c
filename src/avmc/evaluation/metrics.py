"""Per-episode metrics of a reaching trace and their summaries (mean, 95 % CI, n)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import ClassVar

import numpy as np

from avmc.evaluation.stats import Summary

__all__ = [
    "EpisodeMetrics",
    "MetricSummaries",
    "SETTLE_RADIUS_M",
    "SUCCESS_RADIUS_M",
    "episode_metrics",
    "summarise",
]

SUCCESS_RADIUS_M = 0.12  # the paper's success threshold
# The band the error must enter and stay in for the arm to count as settled [m].
SETTLE_RADIUS_M = 0.05
# Error-rate sign changes slower than this [m/s] are ignored when counting oscillations.
OSCILLATION_DEADBAND_M_S = 0.01


@dataclass(frozen=True)
class EpisodeMetrics:
    """What one episode achieved (SI units)."""

    final_error_m: float
    reach_time_s: float  # first time the error < 0.12 m; NaN if never
    success: bool  # final error < 0.12 m
    peak_force_n: float
    mean_force_n: float
    contact_fraction: float
    episode_return: float
    torque_rms_nm: float
    overshoot_m: float  # largest rebound of the error above its running minimum, per target
    oscillation_count: int  # sign changes of the error rate beyond the deadband, per target
    unstable: bool
    # from the last target's start (the reset, or the last jump) until the error stays within
    # SETTLE_RADIUS_M; NaN if it is not within it at the end
    settling_time_s: float = math.nan
    filter_active_fraction: float = math.nan  # steps where the passivity filter changed gains
    refused_energy_j: float = math.nan  # energy the filter refused to inject
    # the terms of eq. 9 summed over the episode; the torque term under both readings
    return_error: float = math.nan
    return_torque_total: float = math.nan
    return_torque_task: float = math.nan
    return_force: float = math.nan


def episode_metrics(
    error_m: np.ndarray,
    force_rep_n: np.ndarray,
    reward: np.ndarray,
    torque_nm: np.ndarray,
    timestep_s: float,
    unstable: bool = False,
    filter_active: np.ndarray | None = None,
    refused_energy_j: np.ndarray | None = None,
    reward_terms: np.ndarray | None = None,
    segment_starts: np.ndarray | None = None,
) -> EpisodeMetrics:
    """Metrics from per-step arrays (error after each step, F_rep, reward, torques (T, nv);
    ``reward_terms`` (T, 4): error, torque total, torque task and force terms of eq. 9;
    ``segment_starts``: the steps whose error is to a new target, where it jumped). Overshoot
    and oscillations are counted within each target's segment, not across a jump."""
    sums = (reward_terms.sum(axis=0) if reward_terms is not None
            else np.full(4, math.nan))
    below = np.nonzero(error_m < SUCCESS_RADIUS_M)[0]
    reach_time = float((below[0] + 1) * timestep_s) if below.size else math.nan
    bounds = [0, *sorted(int(s) for s in (segment_starts if segment_starts is not None else ())
                         if 0 < s < error_m.size), error_m.size]
    overshoot, oscillations = 0.0, 0
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        segment = error_m[a:b]
        overshoot = max(overshoot, float(np.max(segment - np.minimum.accumulate(segment),
                                                initial=0.0)))
        rate = np.diff(segment) / timestep_s
        signs = np.sign(rate[np.abs(rate) > OSCILLATION_DEADBAND_M_S])
        oscillations += int(np.count_nonzero(np.diff(signs)))
    last = error_m[bounds[-2]:]
    outside = np.nonzero(~(last < SETTLE_RADIUS_M))[0]
    settling = (math.nan if outside.size and outside[-1] == last.size - 1
                else float((outside[-1] + 2 if outside.size else 1) * timestep_s))
    final = float(error_m[-1])
    return EpisodeMetrics(
        final_error_m=final,
        reach_time_s=reach_time,
        success=bool(final < SUCCESS_RADIUS_M and not unstable),
        peak_force_n=float(force_rep_n.max(initial=0.0)),
        mean_force_n=float(force_rep_n.mean()),
        contact_fraction=float(np.mean(force_rep_n > 0.0)),
        episode_return=float(reward.sum()),
        torque_rms_nm=float(np.sqrt(np.mean(torque_nm**2))),
        overshoot_m=overshoot,
        oscillation_count=oscillations,
        unstable=unstable,
        settling_time_s=settling,
        filter_active_fraction=(float(np.mean(filter_active)) if filter_active is not None
                                else math.nan),
        refused_energy_j=(float(np.sum(refused_energy_j)) if refused_energy_j is not None
                          else math.nan),
        return_error=float(sums[0]),
        return_torque_total=float(sums[1]),
        return_torque_task=float(sums[2]),
        return_force=float(sums[3]),
    )


@dataclass(frozen=True)
class MetricSummaries:
    """Every metric over a set of episodes, as :class:`Summary` (the keys of metrics.json).

    Reach and settling times are summarised over the episodes that reached or settled; the
    passivity filter's figures are None when the filter was off.
    """

    final_error_m: Summary
    reach_time_s: Summary
    success_rate: Summary
    peak_force_n: Summary
    mean_force_n: Summary
    contact_fraction: Summary
    episode_return: Summary
    torque_rms_nm: Summary
    overshoot_m: Summary
    oscillation_count: Summary
    unstable_rate: Summary
    settling_time_s: Summary
    return_error: Summary
    return_torque_total: Summary
    return_torque_task: Summary
    return_force: Summary
    filter_active_fraction: Summary | None = None
    refused_energy_j: Summary | None = None

    # metrics.json key -> the EpisodeMetrics field it summarises
    EPISODE_FIELD: ClassVar = {"success_rate": "success", "unstable_rate": "unstable"}
    # metrics added since the first release: missing from older records, read as empty
    ADDED: ClassVar = ("settling_time_s",)
    # metrics.json calls the return "return" (a Python keyword)
    JSON_KEY: ClassVar = {"episode_return": "return"}

    def to_dict(self) -> dict[str, dict]:
        return {self.JSON_KEY.get(f.name, f.name): asdict(getattr(self, f.name))
                for f in fields(self) if getattr(self, f.name) is not None}

    @classmethod
    def from_dict(cls, record: dict) -> MetricSummaries:
        """From the dict of :meth:`to_dict` (null numbers as NaN); ValueError if incomplete."""
        values = {}
        for f in fields(cls):
            key = cls.JSON_KEY.get(f.name, f.name)
            item = record.get(key)
            if item is None:
                if f.default is None:
                    continue
                if f.name in cls.ADDED:  # a record written before the metric existed
                    values[f.name] = Summary(math.nan, math.nan, 0)
                    continue
                raise ValueError(f"metric {key!r} missing")
            try:
                mean, ci95 = (math.nan if item.get(k) is None else float(item[k])
                              for k in ("mean", "ci95"))
                values[f.name] = Summary(mean, ci95, int(item["n"]))
            except (AttributeError, KeyError, TypeError, ValueError):
                raise ValueError(f"metric {key!r} is not a summary: {item!r}") from None
        return cls(**values)


def summarise(episodes: list[EpisodeMetrics]) -> MetricSummaries:
    """Every metric over ``episodes``; the filter's figures only when the filter was on."""
    filtered = any(math.isfinite(e.filter_active_fraction) for e in episodes)
    values = {}
    for f in fields(MetricSummaries):
        source = MetricSummaries.EPISODE_FIELD.get(f.name, f.name)
        if f.default is None and not filtered:
            continue
        values[f.name] = Summary.of([float(getattr(e, source)) for e in episodes])
    return MetricSummaries(**values)
