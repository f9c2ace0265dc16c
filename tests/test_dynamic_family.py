"""The dynamic task family: a target jump, an obstacle entering, an actuation delay, and the
per-target metrics that judge stability in it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import avmc
from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.reach import ReachEnv, scenario_distribution
from avmc.errors import InputError
from avmc.evaluation.episode import run_episode
from avmc.evaluation.evaluate import trace_metrics
from avmc.evaluation.metrics import SETTLE_RADIUS_M, episode_metrics
from avmc.robot.contact import ContactGeoms, ObstacleSet, apply_obstacle_forces
from avmc.robot.kinematics import DataViews
from avmc.robot.scenario import ObstacleEntry, ScenarioDistribution, sample_scenarios
from avmc.robot.scene import Scene


def dynamic(configuration: str = "E", **settings) -> EnvConfig:
    return EnvChoice(family="dynamic", configuration=configuration, settings=settings).apply()


def test_paper_scenarios_draw_nothing_for_motion():
    """Off by default: the paper's streams stay as they were, the first dynamic scenario shares
    the paper's start, target and obstacles (its extra draws come after them)."""
    paper = sample_scenarios(3, 7)
    assert all(s.second_target_m is None and s.delay_steps == 0 and not s.obstacle_entries
               for s in paper)
    moving = sample_scenarios(3, 7, dist=scenario_distribution(dynamic("4-6-E")))
    first = moving[0]
    assert (first.start_q_rad, first.target_m) == (paper[0].start_q_rad, paper[0].target_m)
    assert [o.center_m for o in first.obstacles] == [o.center_m for o in paper[0].obstacles]
    for s in moving:
        low, high = 0.10, 0.25
        assert low <= np.linalg.norm(np.subtract(s.second_target_m, s.target_m)) <= high
        assert 1.0 <= s.target_jump_s <= 1.5 and 0 <= s.delay_steps <= 12
        assert len(s.obstacle_entries) == len(s.obstacles) == 1
        assert 0.0 <= s.payload_kg <= 2.0


def test_bad_motion_ranges_are_refused():
    with pytest.raises(InputError, match="target_jump_s"):
        ScenarioDistribution(target_jump_s=(2.0, 1.0))
    with pytest.raises(ValueError, match="actuation_delay_steps"):
        dynamic(disturbances={"actuation_delay_steps": (3, 1)})
    with pytest.raises(InputError, match="obstacle_entry_speed_m_s"):
        ReachEnv(family="dynamic", motion={"obstacle_entry_distance_m": (0.1, 0.2),
                                           "obstacle_entry_speed_m_s": (-1.0, 0.1)})


def test_obstacle_entry_moves_at_its_speed_and_rests():
    entry = ObstacleEntry((0.0, 0.2, 0.5), 0.1, 0.5)
    rest = np.array([0.0, 0.0, 0.5])
    center, velocity = np.empty(3), np.empty(3)
    entry.at(0.2, rest, center, velocity)
    assert np.allclose(center, entry.start_m) and not velocity.any()
    entry.at(1.0, rest, center, velocity)
    assert np.allclose(center, (0.0, 0.15, 0.5)) and np.allclose(velocity, (0.0, -0.1, 0.0))
    entry.at(10.0, rest, center, velocity)
    assert np.allclose(center, rest) and not velocity.any()


def test_target_jumps_once_and_the_error_is_to_the_new_target():
    env = ReachEnv(config=dynamic("4-6-E"))
    env.reset(seed=3)
    scenario = env.scenario
    jump_step = round(scenario.target_jump_s / env.scene.timestep_s)
    jumps, mocap = [], []
    for t in range(env.config.episode_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        mocap.append(env.scene.data.mocap_pos[env.scene._obstacle_mocap[0]].copy())
        if "target_jumped" in info:
            jumps.append(t)
            hand = env.scene.data.site_xpos[env.vmc.site_ids[-1]]
            assert info["error_m"] == pytest.approx(
                np.linalg.norm(np.subtract(scenario.second_target_m, hand)))
        if terminated or truncated:
            break
    assert jumps == [jump_step - 1]
    assert np.allclose(env.scene.target_m, scenario.second_target_m)
    assert env.references_m[-1] == pytest.approx(np.asarray(scenario.second_target_m))
    # posture springs keep their points; the obstacle moved at most at its speed per step
    steps = np.linalg.norm(np.diff(np.array(mocap), axis=0), axis=1)
    entry = scenario.obstacle_entries[0]
    assert steps.max() <= entry.speed_m_s * env.scene.timestep_s + 1e-12
    assert np.allclose(mocap[-1], scenario.obstacles[0].center_m) or steps[-1] > 0


def test_the_torque_reaches_the_motors_delay_steps_later():
    env = ReachEnv(config=dynamic(disturbances={"actuation_delay_steps": (3, 3)}))
    env.reset(seed=0)
    computed, applied = [], []
    for _ in range(10):
        env.step(np.full(env.action_space.shape, 0.5, dtype=np.float32))
        computed.append(env._out.task_torque_nm.copy())
        applied.append(env.scene.data.ctrl.copy())
    assert not np.any(applied[:3])
    for t in range(3, 10):
        assert np.array_equal(applied[t], computed[t - 3])


def test_contact_damping_is_relative_to_the_obstacle():
    """An obstacle moving into a resting arm pushes harder by b (n . v): the damper acts on the
    relative normal speed."""
    scene = Scene(1)
    scene.reset(sample_scenarios(1, 0)[0])
    views = DataViews.of(scene.data)
    hand = scene.model.geom("hand_geom").id
    geom = ContactGeoms.from_model(scene.model, [hand])  # one contact: one normal
    center = scene.data.geom_xpos[hand] + np.array([0.0, 0.0, 0.05])
    sphere = ObstacleSet(center[None], np.array([0.06]), np.array([1000.0]), np.array([20.0]),
                         np.ones(1), np.zeros((1, 3)))
    still = apply_obstacle_forces(views, geom, sphere, np.zeros(scene.model.nv))
    assert still > 0.0
    sphere.velocity_m_s[0] = (0.0, 0.0, -0.1)  # toward the arm below it
    pushing = apply_obstacle_forces(views, geom, sphere, np.zeros(scene.model.nv))
    assert still < pushing <= still + 20.0 * 0.1 + 1e-9


def test_metrics_count_overshoot_and_oscillations_per_target():
    dt = 1 / 240
    approach = np.linspace(0.3, 0.01, 200)
    jump = np.linspace(0.2, 0.01, 200)
    error = np.concatenate([approach, jump])
    zeros = np.zeros(error.size)
    torque = np.zeros((error.size, 7))
    whole = episode_metrics(error, zeros, zeros, torque, dt)
    split = episode_metrics(error, zeros, zeros, torque, dt, segment_starts=np.array([200]))
    assert whole.overshoot_m == pytest.approx(0.19)  # the jump read as a rebound
    assert split.overshoot_m == 0.0 and split.oscillation_count == 0
    # settled from the step whose error is first below the band, counted from the jump
    first_inside = int(np.nonzero(jump < SETTLE_RADIUS_M)[0][0])
    assert split.settling_time_s == pytest.approx((first_inside + 1) * dt)
    ringing = np.concatenate([approach, 0.01 + 0.06 * np.abs(np.sin(np.arange(200) / 5))])
    assert np.isnan(episode_metrics(ringing, zeros, zeros, torque, dt,
                                    segment_starts=np.array([200])).settling_time_s)


def test_snapshot_continues_after_the_jump_with_the_delay_line():
    env = ReachEnv(config=dynamic("4-6-E", obstacle_observation=True))
    env.reset(seed=5)
    action = np.full(env.action_space.shape, 0.2, dtype=np.float32)
    jump_step = round(env.scenario.target_jump_s / env.scene.timestep_s)
    for _ in range(jump_step + 5):
        env.step(action)
    copy = ReachEnv(config=env.config)
    copy.reset(seed=0)
    copy.restore(env.snapshot())
    assert np.array_equal(copy.scene.obstacles.center_m, env.scene.obstacles.center_m)
    for _ in range(30):
        a = env.step(action)
        b = copy.step(action)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_gym_make_and_an_episode_with_best_fixed_gains():
    env = gym.make(avmc.ENV_ID, family="dynamic", configuration="E")
    assert env.unwrapped.config.damping_range_n_s_per_m == (0.5, 120.0)
    reach = env.unwrapped
    scenario = sample_scenarios(1, 0, dist=reach.distribution)[0]
    trace = run_episode(reach, lambda obs: np.zeros(2, dtype=np.float32), scenario)
    assert trace.segment_starts.size == 1
    metrics = trace_metrics(trace, reach.step_s)
    assert np.isfinite(metrics.overshoot_m) and not metrics.unstable


def test_commands_take_the_family(tmp_path):
    """eval and robustness with --family dynamic: the family's delay, payload and friction stay
    under a robustness knob that is another, and the delay is a knob of its own."""
    import json

    from avmc.cli import main
    from avmc.experiments.controllers import resolve_controller
    from avmc.experiments.robustness import robustness

    assert main(["schedule", "--nodes", "E", "--family", "dynamic", "--law", "constant",
                 "--trials", "2", "--episodes-per-trial", "1", "--episodes", "1",
                 "--out", str(tmp_path / "laws")]) == 0
    row = json.loads((tmp_path / "laws" / "headroom.json").read_text())[0]
    assert row["env"]["motion"]["target_jump_s"] == [1.0, 1.5]
    assert main(["tune-baseline", "--nodes", "E", "--family", "dynamic", "--trials", "2",
                 "--episodes-per-trial", "1", "--out", str(tmp_path / "tuned")]) == 0
    assert main(["eval", "--controller", "best-fixed", "--nodes", "E", "--family", "dynamic",
                 "--episodes", "2", "--out", str(tmp_path / "eval")]) == 0
    record = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert record["env_config"]["disturbances"]["actuation_delay_steps"] == [0, 12]
    assert "settling_time_s" in record and "overshoot_m" in record["episodes"][0]
    seen = []
    import avmc.experiments.robustness as module

    original = module.evaluate

    def spy(factory, env, episodes, seed, **kw):
        seen.append(env.disturbances)
        return original(factory, env, episodes, seed, **kw)

    module.evaluate = spy
    try:
        controllers = [resolve_controller("best-fixed", EnvChoice(family="dynamic",
                                                                   configuration="E"))]
        rows = robustness(controllers, 1, 0, filters=("none",),
                          levels={"payload_kg": (0.0, 1.0), "actuation_delay_steps": (0.0, 4.0)},
                          log=lambda *_: None)
    finally:
        module.evaluate = original
    assert len(rows) == 4
    assert all(d.actuation_delay_steps == (0, 12) and d.payload_range_kg == (0.0, 2.0)
               for d in seen[:2])
    assert seen[-1].actuation_delay_steps == (4, 4) and seen[-1].joint_friction_nm == 0.2



def test_the_system_state_holds_the_torques_in_flight_in_the_order_they_land():
    """ReachEnv.system_state: the delay line's torques, the next to be applied first, in units
    of the torque limit; the obstacle's centre, radius and velocity; the payload."""
    env = ReachEnv(config=dynamic(disturbances={"actuation_delay_steps": (3, 5),
                                                "payload_range_kg": (1.0, 1.0)}))
    env.reset(seed=0)
    delay = env.scenario.delay_steps
    assert 3 <= delay <= 5
    nv, slots = env.scene.model.nv, env.config.n_obstacles
    assert env.system_state_size == 11 * slots + 5 * nv + 1
    action = np.full(env.action_space.shape, 0.5, dtype=np.float32)
    for _ in range(delay + 4):
        env.step(action)
        state = env.system_state()
        flight = state[11 * slots:11 * slots + 5 * nv].reshape(5, nv)
        limit = env.scene.torque_limit_nm
        env.step(action)
        # the first row is what the motors get at the next step, as commanded (ctrl)
        np.testing.assert_allclose(flight[0] * limit, env.scene.data.ctrl, atol=1e-9)
        assert not flight[delay:].any()  # rows beyond this episode's delay pad with zeros
    obstacles = env.scene.obstacles
    state = env.system_state()
    np.testing.assert_array_equal(state[:3], obstacles.center_m[0])
    assert state[3] == obstacles.radius_m[0]
    np.testing.assert_array_equal(state[4:7], obstacles.velocity_m_s[0])
    assert state[-1] == pytest.approx(1.0)  # the payload [kg]


def test_a_jump_reports_the_step_as_the_old_task_saw_it():
    """info['observation_before_jump']: the same arm state, the error and target of the
    target before the jump."""
    env = ReachEnv(config=dynamic("4-6-E"))
    env.reset(seed=5)
    old_target = env.scene.target_m.copy()
    action = np.full(env.action_space.shape, 0.2, dtype=np.float32)
    while True:
        obs, _, _, _, info = env.step(action)
        if info.get("target_jumped"):
            break
        assert "observation_before_jump" not in info
    before, layout = info["observation_before_jump"], env.layout
    ee = layout.end_effector
    np.testing.assert_allclose(before[layout.target], old_target, atol=1e-6)
    np.testing.assert_array_equal(before[layout.position(ee)], obs[layout.position(ee)])
    np.testing.assert_allclose(before[layout.error(ee)],
                               old_target - obs[layout.position(ee)], atol=1e-6)
    assert not np.allclose(obs[layout.target], old_target)


def test_a_scenario_with_a_longer_delay_than_the_config_draws_is_refused_a_system_state():
    from dataclasses import replace

    env = ReachEnv(config=dynamic(disturbances={"actuation_delay_steps": (0, 2)}))
    scenario = replace(sample_scenarios(1, 0, dist=env.distribution)[0], delay_steps=6)
    env.reset(options={"scenario": scenario})
    with pytest.raises(ValueError, match="longer than the config's longest"):
        env.system_state()
