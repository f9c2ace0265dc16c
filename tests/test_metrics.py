"""Episode metrics and their confidence intervals on traces with known answers."""

import numpy as np
import pytest
from scipy import stats

from avmc.evaluation.metrics import MetricSummaries, episode_metrics, summarise
from avmc.evaluation.stats import Summary

DT = 1 / 240


def test_metrics_of_a_known_trace():
    error = np.array([0.30, 0.20, 0.11, 0.05, 0.08, 0.04, 0.06, 0.05])
    force = np.array([0.0, 0.0, 10.0, 30.0, 0.0, 0.0, 0.0, 0.0])
    torque = np.full((8, 7), 2.0)
    m = episode_metrics(error, force, -error**2, torque, DT)
    assert m.final_error_m == pytest.approx(0.05)
    assert m.reach_time_s == pytest.approx(3 * DT)  # below 0.12 m after the third step
    assert m.success
    assert m.peak_force_n == 30.0 and m.mean_force_n == pytest.approx(5.0)
    assert m.contact_fraction == pytest.approx(0.25)
    assert m.torque_rms_nm == pytest.approx(2.0)
    assert m.overshoot_m == pytest.approx(0.03)  # 0.05 -> 0.08
    assert m.oscillation_count == 4  # down, up, down, up, down
    assert m.episode_return == pytest.approx(-(error**2).sum())


def test_never_reaching_gives_nan_reach_time_and_failure():
    m = episode_metrics(np.linspace(0.5, 0.2, 10), np.zeros(10), np.zeros(10), np.zeros((10, 7)),
                        DT)
    assert np.isnan(m.reach_time_s) and not m.success and m.overshoot_m == 0.0


def test_summary_ci_is_student_t():
    x = np.array([1.0, 2.0, 4.0, 7.0])
    s = Summary.of(x)
    half = stats.t.ppf(0.975, 3) * x.std(ddof=1) / 2
    assert (s.mean, s.n) == (3.5, 4) and s.ci95 == pytest.approx(half)
    assert Summary.of([np.nan, 1.0]).n == 1
    assert Summary.of([]).n == 0


def test_summarise_has_every_key():
    m = episode_metrics(np.array([0.3, 0.1]), np.zeros(2), np.zeros(2), np.zeros((2, 7)), DT)
    summaries = summarise([m, m])
    keys = summaries.to_dict()
    assert MetricSummaries.from_dict(keys) == summaries
    for key in ("final_error_m", "reach_time_s", "success_rate", "peak_force_n", "mean_force_n",
                "contact_fraction", "return", "torque_rms_nm"):
        assert set(keys[key]) == {"mean", "ci95", "n"}


def test_paired_test_sees_a_shift_that_welch_misses():
    """Two controllers on the same scenarios: the scenario-to-scenario spread is shared, so the
    paired test finds a small consistent difference that Welch's test cannot."""
    from avmc.evaluation.stats import paired, welch

    rng = np.random.default_rng(0)
    scenario = rng.normal(0.0, 5.0, 40)  # how hard each scenario is
    a = scenario + rng.normal(0.0, 0.3, 40)
    b = scenario + 0.5 + rng.normal(0.0, 0.3, 40)
    assert paired(b, a)[1] < 1e-6 < 0.5 < welch(b, a)[1]
    assert np.isnan(paired(a, a)[1])  # no spread: NaN, not p = 0
    with pytest.raises(ValueError):
        paired(a, b[:10])
