"""ReachEnv: the Gymnasium contract, determinism, reward bookkeeping and graceful failure."""

import dataclasses
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import avmc
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.robot import native, panda
from avmc.robot.scenario import ScenarioDistribution, sample_scenarios

SHAPES = {"E": (12, 2), "6-E": (21, 5), "4-6-E": (30, 8)}


@pytest.mark.parametrize("config", SHAPES)
def test_gymnasium_and_sb3_checkers(config):
    env = gym.make(avmc.ENV_ID, configuration=config)
    assert env.observation_space.shape == (SHAPES[config][0],)
    assert env.action_space.shape == (SHAPES[config][1],)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_env_checker.check_env(ReachEnv(configuration=config), warn=True)


def _rollout(seed: int, steps: int = 200):
    env = ReachEnv()
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, r, *_ = env.step(env.action_space.sample())
        observations.append(obs)
        rewards.append(r)
    return np.array(observations), np.array(rewards)


def test_same_seed_same_trajectory():
    obs_a, rew_a = _rollout(11)
    obs_b, rew_b = _rollout(11)
    obs_c, _ = _rollout(12)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a, obs_c)


def test_observation_layout_and_reward_terms():
    env = ReachEnv(node_reference="shared", torque_term="total")  # the literal reading
    scenario = sample_scenarios(1, 0)[0]
    obs, info = env.reset(options={"scenario": scenario})
    data, target = env.scene.data, np.array(scenario.target_m)
    for i, site in enumerate(("link4_origin", "link6_origin", "ee")):
        np.testing.assert_allclose(obs[9 * i : 9 * i + 3], data.site(site).xpos, atol=1e-6)
        np.testing.assert_allclose(obs[9 * i + 3 : 9 * i + 6], 0.0, atol=1e-6)  # at rest
        np.testing.assert_allclose(obs[9 * i + 6 : 9 * i + 9], target - data.site(site).xpos,
                                   atol=1e-6)
    np.testing.assert_allclose(obs[27:], target, atol=1e-6)
    assert info["error_m"] == pytest.approx(np.linalg.norm(target - data.site("ee").xpos))
    total_steps, saw_contact = 0, False
    while True:
        obs, reward, terminated, truncated, info = env.step(np.ones(8, dtype=np.float32))
        total_steps += 1
        parts = info["reward_error"] + info["reward_torque"] + info["reward_force"]
        assert reward == pytest.approx(parts)
        assert info["reward_error"] == pytest.approx(-info["error_m"] ** 2)
        assert info["reward_torque"] == pytest.approx(
            -1e-4 * float(env.last_torque_nm @ env.last_torque_nm))
        assert info["reward_force"] == pytest.approx(-1e-4 * info["force_rep_n"] ** 2)
        saw_contact |= info["force_rep_n"] > 0
        assert not terminated
        if truncated:
            break
    assert total_steps == 600
    assert env.elapsed_steps * env.scene.timestep_s == pytest.approx(2.5)


def test_step_before_reset_and_wrong_shape_are_errors():
    env = gym.make(avmc.ENV_ID)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(8, dtype=np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, dtype=np.float32))


def test_nan_action_ends_episode_flagged():
    env = ReachEnv()
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.full(8, np.nan, dtype=np.float32))
    assert terminated and not truncated
    assert info["invalid_action"] and not info["unstable"]
    assert np.isfinite(reward) and reward < 0 and np.all(np.isfinite(obs))


def test_exploding_gains_end_episode_flagged_without_exception(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to MUJOCO_LOG.TXT in the cwd
    env = ReachEnv(stiffness_range_n_per_m=(1e9, 1e10), damping_range_n_s_per_m=(1e7, 1e8),
                   torque_limit="paper")
    # with clipping at 120 N m nothing explodes, so lift the limit to make the physics fail
    env.scene.model.jnt_actfrcrange[:] = [-1e12, 1e12]
    env.vmc.torque_limit_nm[:] = 1e12
    env.reset(seed=0)
    for _ in range(600):
        obs, reward, terminated, truncated, info = env.step(np.ones(8, dtype=np.float32))
        if terminated:
            break
    assert terminated and info["unstable"], "the simulation should have been flagged unstable"
    assert "reason" in info and np.isfinite(reward) and np.all(np.isfinite(obs))
    obs, _ = env.reset(seed=1)  # reset restores a valid state and clears MuJoCo's warnings
    assert np.all(np.isfinite(obs)) and not env.scene.data.warning.number.any()



def _trajectory(env: ReachEnv, actions: np.ndarray, **reset) -> tuple[np.ndarray, dict]:
    env.reset(**reset)
    rows = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        scene = env.scene
        rows.append(np.concatenate([obs, [reward, info["force_rep_n"]], scene.data.qpos,
                                    scene.data.qvel, scene.data.qfrc_applied,
                                    scene.geom_force_n.ravel(), scene.obstacle_energy_j]))
        if terminated or truncated:
            break
    return np.array(rows), info


@pytest.mark.skipif(not native.AVAILABLE, reason="libmujoco not found beside the bindings")
def test_the_native_step_is_the_python_step_bit_for_bit(tmp_path, monkeypatch):
    """Scene.step through one numba kernel that calls MuJoCo (robot/native.py) against the
    four calls from Python: the same episode, in contact, and the same unstable ending."""
    monkeypatch.chdir(tmp_path)  # MuJoCo's warning log
    pair = [ReachEnv(configuration="4-6-E") for _ in range(2)]
    pair[1].scene.native = False
    scenario = sample_scenarios(6, 0, "train", pair[0].distribution)[1]
    actions = np.random.default_rng(0).uniform(-1, 1, (600, 8)).astype(np.float32)
    (native_rows, _), (python_rows, _) = (_trajectory(e, actions, options={"scenario": scenario})
                                          for e in pair)
    assert native_rows.shape == python_rows.shape == (600, native_rows.shape[1])
    np.testing.assert_array_equal(native_rows, python_rows)
    assert native_rows[:, pair[0].observation_space.shape[0] + 1].max() > 0.5  # pressed
    exploding = [ReachEnv(stiffness_range_n_per_m=(1e9, 1e10),
                          damping_range_n_s_per_m=(1e7, 1e8)) for _ in range(2)]
    exploding[1].scene.native = False
    for env in exploding:
        env.scene.model.jnt_actfrcrange[:] = [-1e12, 1e12]
        env.vmc.torque_limit_nm[:] = 1e12
    ones = np.ones((600, 8), dtype=np.float32)
    (native_rows, native_info), (python_rows, python_info) = (_trajectory(e, ones, seed=0)
                                                              for e in exploding)
    assert native_info["unstable"] and len(native_rows) < 600
    assert native_info["reason"] == python_info["reason"]
    np.testing.assert_array_equal(native_rows, python_rows)


def test_the_python_step_serves_where_the_native_one_is_switched_off():
    import subprocess
    import sys

    code = ("import numpy as np; from avmc.robot import native; from avmc.envs.reach import "
            "ReachEnv; e = ReachEnv(); e.reset(seed=0); e.step(np.zeros(8, np.float32)); "
            "print(native.AVAILABLE, e.scene.native)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "AVMC_NATIVE_STEP": "0"}, check=True)
    assert out.stdout.split() == ["False", "False"]
    # without the flag (this process): the native step wherever the library was found
    assert ReachEnv().scene.native == native.AVAILABLE

def test_torque_stays_within_franka_limits():
    env = ReachEnv(torque_limit="franka")
    env.reset(seed=3)
    limit = panda.torque_limits_nm("franka")
    rng = np.random.default_rng(0)
    for _ in range(300):
        env.step(rng.choice([-1.0, 1.0], size=8).astype(np.float32))
        assert np.all(np.abs(env.last_torque_nm) <= limit + 1e-9)


@pytest.mark.parametrize("bad", [{"configuration": "4-5-E"}, {"lambda_torque": -1.0},
                                 {"episode_steps": 0}, {"torque_limit": "huge"},
                                 {"no_such_key": 1}])
def test_bad_env_config_is_rejected(bad):
    with pytest.raises(ValueError):
        ReachEnv(**bad)


def test_obstacle_observation_option():
    env = ReachEnv(obstacle_observation=True, n_obstacles=2)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (30 + 8,)
    np.testing.assert_allclose(obs[30:33], env.scenario.obstacles[0].center_m, atol=1e-6)


@pytest.mark.parametrize("term", ["total", "task"])
def test_the_torque_term_charges_the_reading_and_reports_both(term):
    from avmc.evaluation.evaluate import evaluate
    from avmc.evaluation.fixed_gains import constant_policy, hand_tuned_action

    env = ReachEnv(torque_term=term)
    env.reset(seed=4)
    action = hand_tuned_action(env.gain_box).astype(np.float32)
    for _ in range(50):
        _, reward, _, _, info = env.step(action)
    out = env._out
    total = -1e-4 * float(out.torque_nm @ out.torque_nm)
    task = -1e-4 * float(out.task_torque_nm @ out.task_torque_nm)
    assert info["reward_torque_total"] == pytest.approx(total)
    assert info["reward_torque_task"] == pytest.approx(task)
    assert info["reward_torque"] == pytest.approx(total if term == "total" else task)
    assert reward == pytest.approx(info["reward_error"] + info["reward_torque"]
                                   + info["reward_force"])
    ev = evaluate(lambda e: constant_policy(hand_tuned_action(e.gain_box)),
                  {"torque_term": term}, 2, seed=0, policy_needs_env=True)
    for episode in ev.episodes:  # each term's size per episode, under both readings
        charged = episode.return_torque_total if term == "total" else episode.return_torque_task
        assert episode.episode_return == pytest.approx(
            episode.return_error + charged + episode.return_force)
        assert episode.return_torque_total < episode.return_torque_task < 0  # gravity costs


def test_observation_extras_a_real_robot_has():
    env = ReachEnv(observe_contact_force=True, observe_joint_torques=True, observe_time=True)
    layout = env.layout
    assert env.observation_space.shape == (30 + 3 + 7 + 1,) == (layout.size,)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs[layout.time][0] == 0.0 and not obs[layout.torques].any()
    action = np.ones(8, dtype=np.float32)
    action[6] = -1.0  # alpha 0: the stiff hand goes straight for the target, past the obstacle
    touched = False
    for t in range(1, 301):
        obs, *_ = env.step(action)
        assert obs[layout.time][0] == pytest.approx(t / 600)
        np.testing.assert_allclose(obs[layout.torques], env.last_torque_nm, rtol=1e-6)
        hand = env.scene.hand_contact_force_n()
        np.testing.assert_allclose(obs[layout.contact], hand, rtol=1e-5, atol=1e-5)
        touched |= bool(np.linalg.norm(hand) > 0)
    assert touched


def test_control_every_holds_the_action_over_physics_steps():
    """A policy period of 10 physics steps is 10 steps of the same action: same state, the
    rewards summed, the episode as long in seconds (60 policy steps for 600 physics steps)."""
    scenario = sample_scenarios(1, 3)[0]
    fine, held = ReachEnv(), ReachEnv(control_every=10)
    fine.reset(options={"scenario": scenario})
    held.reset(options={"scenario": scenario})
    assert held.step_s == pytest.approx(10 * fine.step_s)
    rng = np.random.default_rng(0)
    for _ in range(5):
        action = rng.uniform(-1, 1, fine.action_space.shape).astype(np.float32)
        rewards, errors, peak = [], [], 0.0
        for _ in range(10):
            _, r, *_, info_fine = fine.step(action)
            rewards.append(r)
            errors.append(info_fine["reward_error"])
            peak = max(peak, info_fine["force_rep_n"])
        obs_held, r_held, _, _, info_held = held.step(action)
        np.testing.assert_allclose(held.scene.data.qpos, fine.scene.data.qpos, atol=1e-12)
        assert r_held == pytest.approx(sum(rewards))
        assert info_held["reward_error"] == pytest.approx(sum(errors))
        assert info_held["force_rep_n"] == pytest.approx(peak)
    held.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        *_, truncated, _ = held.step(np.zeros(8, dtype=np.float32))
        steps += 1
    assert steps == 60 and held.elapsed_steps == 600
    with pytest.raises(ValueError):
        ReachEnv(control_every=0)


def test_fragile_obstacles_cost_what_they_are_drawn_and_observed():
    """The fragile family: each obstacle's cost is drawn log-uniform in the range, observed as
    log10(cost) / 2 and charged in eq. 9's force term; without the range nothing changes."""
    env = ReachEnv(obstacle_cost_range=(0.01, 100.0), observe_obstacle_cost=True)
    assert env.observation_space.shape == (31,)
    costs = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        cost = env.scenario.obstacles[0].cost_scale
        assert 0.01 <= cost <= 100.0
        assert obs[env.layout.obstacle_costs][0] == pytest.approx(0.5 * np.log10(cost))
        costs.append(cost)
    assert min(costs) < 0.1 and max(costs) > 10  # spread over the four decades
    action = np.ones(8, dtype=np.float32)
    action[6] = -1.0  # alpha 0: the stiff hand presses on the obstacle
    env.reset(seed=1)
    cost, pressed = env.scenario.obstacles[0].cost_scale, False
    for _ in range(300):
        _, _, terminated, _, info = env.step(action)
        force = info["force_rep_n"]
        assert info["reward_force"] == pytest.approx(-env.config.lambda_force * cost * force**2)
        pressed |= force > 1.0
    assert pressed
    plain = ReachEnv()
    assert plain.reset(seed=1)[1]["error_m"] > 0
    assert plain.scenario.obstacles[0].cost_scale == 1.0
    # the paper's scenario stream stays the same when no cost is drawn
    assert sample_scenarios(3, 5) == sample_scenarios(3, 5, dist=ScenarioDistribution())
    for bad in ({"obstacle_cost_range": (0.0, 1.0)}, {"obstacle_cost_range": (2.0, 1.0)},
                {"observe_obstacle_cost": True, "n_obstacles": 0}):
        with pytest.raises(ValueError):
            ReachEnv(**bad)
    with pytest.raises(InputError):
        ScenarioDistribution(obstacle_cost_range=(-1.0, 1.0))


def test_a_drawn_payload_is_carried_by_the_scenario():
    """``payload_range_kg`` draws the payload with the scenario: held-out evaluation sees the
    same payloads whichever policy runs, and an uncompensated payload makes the hand sag."""
    dist = ScenarioDistribution(n_obstacles=0, payload_range_kg=(0.0, 4.0))
    first, again = sample_scenarios(20, 0, dist=dist), sample_scenarios(20, 0, dist=dist)
    assert first == again
    payloads = [s.payload_kg for s in first]
    assert all(0.0 <= p <= 4.0 for p in payloads) and max(payloads) - min(payloads) > 1.0
    errors = []
    for payload_kg in (0.0, 4.0):  # one scenario, two payloads
        scenario = dataclasses.replace(first[0], payload_kg=payload_kg)
        env = ReachEnv(configuration="E", n_obstacles=0,
                       disturbances={"payload_range_kg": (0.0, 4.0)})
        env.reset(options={"scenario": scenario})
        for _ in range(600):
            *_, info = env.step(np.zeros(2, dtype=np.float32))
        errors.append(info["error_m"])
    assert errors[1] > errors[0] + 0.01


def test_env_choices_apply_in_one_order_on_a_base():
    """Defaults (or a trained run's own) < family < reading < single settings."""
    from avmc.envs.config import EnvChoice, EnvConfig

    base = EnvConfig(configuration="E", torque_limit="franka", lambda_force=5e-4)
    choice = EnvChoice(family="fragile", reading="literal",
                       settings={"torque_term": "task", "lambda_force": None})
    env = choice.apply(base)
    assert (env.configuration, env.torque_limit, env.lambda_force) == ("E", "franka", 5e-4)
    assert env.obstacle_cost_range == (0.01, 100.0)  # the family's
    assert env.node_reference == "shared" and env.torque_term == "task"  # flag over reading
    assert env.reading == "literal-task"
    assert EnvChoice(configuration="6-E").apply().configuration == "6-E"
    assert EnvChoice().apply() == EnvConfig()


def test_an_env_from_an_env_config_equals_one_from_its_settings():
    from avmc.envs.config import EnvConfig

    config = EnvConfig(configuration="6-E", n_obstacles=2)
    a, b = ReachEnv(config=config), ReachEnv(**config.model_dump())
    assert a.config == b.config
    obs_a, _ = a.reset(seed=4)
    obs_b, _ = b.reset(seed=4)
    np.testing.assert_array_equal(obs_a, obs_b)
    with pytest.raises(TypeError):
        ReachEnv(config=config, n_obstacles=1)


def test_the_reward_is_eq_9_of_its_terms():
    from avmc.envs.reward import REWARD_TERMS, reach_reward

    reward, terms = reach_reward(0.1, (4.0, 1.0), 3.0, [3.0], None, 1e-2, 1e-3, False)
    assert set(terms) == set(REWARD_TERMS)
    assert terms["reward_torque"] == terms["reward_torque_task"] == pytest.approx(-1e-2)
    assert reward == pytest.approx(-0.01 - 1e-2 - 1e-3 * 9.0)
    weighted, _ = reach_reward(0.1, (4.0, 1.0), 3.0, [1.0, 2.0], np.array([4.0, 1.0]), 1e-2,
                               1e-3, True)
    assert weighted == pytest.approx(-0.01 - 4e-2 - 1e-3 * (2.0 * 1.0 + 1.0 * 2.0) ** 2)


def test_render_without_a_render_mode_warns_and_returns_none():
    env = ReachEnv(configuration="E")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render mode"):
        assert env.render() is None
