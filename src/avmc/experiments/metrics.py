"""Per-episode metrics of a reaching trace and their summaries (mean, 95 % CI, n)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

SUCCESS_RADIUS_M = 0.12  # the paper's success threshold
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
    overshoot_m: float  # largest rebound of the error above its running minimum
    oscillation_count: int  # sign changes of the error rate beyond the deadband
    unstable: bool
    filter_active_fraction: float = float("nan")  # steps where the passivity filter changed gains
    refused_energy_j: float = float("nan")  # energy the filter refused to inject


def episode_metrics(
    error_m: np.ndarray,
    force_rep_n: np.ndarray,
    reward: np.ndarray,
    torque_nm: np.ndarray,
    timestep_s: float,
    unstable: bool = False,
    filter_active: np.ndarray | None = None,
    refused_energy_j: np.ndarray | None = None,
) -> EpisodeMetrics:
    """Metrics from per-step arrays (error after each step, F_rep, reward, torques (T, nv))."""
    below = np.nonzero(error_m < SUCCESS_RADIUS_M)[0]
    reach_time = float((below[0] + 1) * timestep_s) if below.size else float("nan")
    rate = np.diff(error_m) / timestep_s
    signs = np.sign(rate[np.abs(rate) > OSCILLATION_DEADBAND_M_S])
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
        overshoot_m=float(np.max(error_m - np.minimum.accumulate(error_m), initial=0.0)),
        oscillation_count=int(np.count_nonzero(np.diff(signs))),
        unstable=unstable,
        filter_active_fraction=(float(np.mean(filter_active)) if filter_active is not None
                                else float("nan")),
        refused_energy_j=(float(np.sum(refused_energy_j)) if refused_energy_j is not None
                          else float("nan")),
    )


@dataclass(frozen=True)
class Summary:
    """Mean with the half-width of its 95 % confidence interval (Student t) over n values."""

    mean: float
    ci95: float
    n: int

    @classmethod
    def of(cls, values) -> Summary:
        x = np.asarray(values, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return cls(float("nan"), float("nan"), 0)
        if x.size == 1:
            return cls(float(x[0]), float("nan"), 1)
        half = stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
        return cls(float(x.mean()), float(half), int(x.size))


# Keys of metrics.json and the episode field each summarises.
METRIC_FIELDS = {
    "final_error_m": "final_error_m",
    "reach_time_s": "reach_time_s",
    "success_rate": "success",
    "peak_force_n": "peak_force_n",
    "mean_force_n": "mean_force_n",
    "contact_fraction": "contact_fraction",
    "return": "episode_return",
    "torque_rms_nm": "torque_rms_nm",
    "overshoot_m": "overshoot_m",
    "oscillation_count": "oscillation_count",
    "unstable_rate": "unstable",
    "filter_active_fraction": "filter_active_fraction",
    "refused_energy_j": "refused_energy_j",
}


FILTER_METRICS = ("filter_active_fraction", "refused_energy_j")


def summarise(episodes: list[EpisodeMetrics]) -> dict[str, dict]:
    """Every metric as {"mean", "ci95", "n"}; reach time over the episodes that reached; the
    filter's figures only when the passivity filter was on."""
    filtered = any(np.isfinite(e.filter_active_fraction) for e in episodes)
    return {
        key: asdict(Summary.of([float(getattr(e, field)) for e in episodes]))
        for key, field in METRIC_FIELDS.items()
        if filtered or key not in FILTER_METRICS
    }
