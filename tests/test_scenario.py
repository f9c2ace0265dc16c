"""Scenario sampling: seeded, separate train/eval streams, obstacles where the docs put them."""

import numpy as np
import pytest

from avmc.robot import panda
from avmc.robot.scenario import ScenarioDistribution, sample_scenarios, split_rng


def test_seeded_and_split():
    a = sample_scenarios(5, 3, "eval")
    assert a == sample_scenarios(5, 3, "eval")
    assert a != sample_scenarios(5, 3, "train")
    assert a != sample_scenarios(5, 4, "eval")
    with pytest.raises(ValueError, match="allowed: train, eval"):
        split_rng(0, "test")


def test_scenarios_respect_the_distribution():
    dist = ScenarioDistribution(n_obstacles=2)
    for s in sample_scenarios(200, 0, "train", dist):
        q = np.array(s.start_q_rad)
        assert np.all(np.abs(q - panda.READY_POSE_RAD) <= 0.05 + 1e-12)
        target = np.array(s.target_m)
        assert np.all(target >= dist.target_low_m) and np.all(target <= dist.target_high_m)
        assert len(s.obstacles) == 2
        start_points = np.array([f[:3, 3] for f in panda.dh_frames(q)])
        for o in s.obstacles:
            center = np.array(o.center_m)
            surface_to_target = np.linalg.norm(center - target) - o.radius_m
            assert 0.0 < surface_to_target < 0.14  # "extremely nearby"
            assert 300 <= o.stiffness_n_per_m <= 5000
            assert center[2] - o.radius_m >= dist.floor_clearance_m
            assert np.min(np.linalg.norm(start_points - center, axis=1)) >= o.radius_m + 0.08


def test_invalid_distribution():
    with pytest.raises(ValueError):
        ScenarioDistribution(stiffness_n_per_m=(5000.0, 300.0))
    with pytest.raises(ValueError):
        ScenarioDistribution(n_obstacles=-1)
