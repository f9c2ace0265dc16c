"""Gain laws (experiments/schedules.py): the headroom of adaptation without RL."""

import dataclasses
import json

import numpy as np
import pytest

from avmc.cli import main
from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.evaluation.episode import run_episode
from avmc.evaluation.fixed_gains import constant_policy
from avmc.experiments.schedules import GainLaw, law_env
from avmc.robot.scenario import sample_scenarios


def _with_cost(scenario, cost):
    obstacles = tuple(dataclasses.replace(o, cost_scale=cost) for o in scenario.obstacles)
    return dataclasses.replace(scenario, obstacles=obstacles)


def test_the_fragile_family_has_headroom_the_paper_task_lacks():
    """Which constant gains are best flips with the obstacle's cost: stiff for a cheap one (it
    reaches sooner and pressing costs little), soft for a fragile one. A gain law that reads the
    cost can therefore beat every constant one, which is what the family exists to test."""
    env = ReachEnv(configuration="E", obstacle_cost_range=(0.01, 100.0))
    stiff, soft = constant_policy(np.array([0.0, 0.55])), constant_policy(np.array([-0.72, 0.38]))
    scenarios = sample_scenarios(8, 0, "eval", env.distribution)
    means = {}
    for cost in (0.01, 100.0):
        for name, policy in (("stiff", stiff), ("soft", soft)):
            means[cost, name] = np.mean([run_episode(env, policy, _with_cost(s, cost)).reward.sum()
                                         for s in scenarios])
    assert means[0.01, "stiff"] > means[0.01, "soft"] + 2.0
    assert means[100.0, "soft"] > means[100.0, "stiff"] + 20.0


def test_a_gain_law_reads_its_features_from_the_observation():
    settings = law_env("distance-fragility", EnvConfig(configuration="E",
                                                       obstacle_cost_range=(0.01, 100.0)))
    assert settings.observe_obstacle_cost is True
    env = ReachEnv(config=settings)
    law = GainLaw("distance-fragility", env.layout,
                  np.array([[0.1, 0.0, -0.8], [0.2, 0.5, 0.0]]))
    obs, _ = env.reset(seed=3)
    cost = env.scenario.obstacles[0].cost_scale
    distance = min(np.linalg.norm(obs[env.layout.error(env.layout.end_effector)]) / 0.6, 1.0)
    expected = np.clip([0.1 - 0.8 * 0.5 * np.log10(cost), 0.2 + 0.5 * (distance - 0.5)], -1, 1)
    np.testing.assert_allclose(law(obs), expected, atol=1e-6)
    with pytest.raises(InputError, match="unknown gain law"):
        law_env("clairvoyant")


def test_schedule_command_on_the_fragile_family(tmp_path):
    out = tmp_path / "headroom"
    assert main(["schedule", "--nodes", "E", "--family", "fragile", "--law", "constant",
                 "fragility", "--trials", "2", "--episodes-per-trial", "1", "--episodes", "2",
                 "--out", str(out)]) == 0
    rows = json.loads((out / "headroom.json").read_text())
    assert [r["law"] for r in rows] == ["constant", "fragility"]
    for row in rows:
        assert row["env"]["obstacle_cost_range"] == [0.01, 100.0]
        assert row["episodes_per_trial"] == 1 and row["trials"] == 2
        assert row["held_out"]["return"]["n"] == 2
    assert np.shape(rows[1]["coefficients"]) == (2, 2)
    assert main(["schedule", "--family", "glass", "--out", str(tmp_path / "x")]) == 2
