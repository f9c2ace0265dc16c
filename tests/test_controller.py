"""VMC controller (eqs. 2-4): Jacobians, a hand computation, gravity compensation, limits."""

import mujoco
import numpy as np
import pytest

from avmc.control.configuration import NodeConfiguration
from avmc.control.gains import GainBox, VMCGains
from avmc.control.vmc import VirtualModelController
from avmc.robot import panda
from avmc.robot.scenario import Scenario
from avmc.robot.scene import Scene


def _scene_at(q, qvel=None):
    scene = Scene(n_obstacles=0)
    scene.reset(Scenario(tuple(q), (0.5, 0.0, 0.4)))
    if qvel is not None:
        scene.data.qvel[:] = qvel
        mujoco.mj_step1(scene.model, scene.data)
    return scene


@pytest.mark.parametrize("config", ["E", "6-E", "4-6-E"])
def test_node_jacobians_equal_mujoco_and_finite_differences(config):
    rng = np.random.default_rng(3)
    q = rng.uniform(panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD)
    scene = _scene_at(q)
    model, data = scene.model, scene.data
    vmc = VirtualModelController.compile(model, NodeConfiguration.parse(config),
                                         scene.torque_limit_nm)
    jac = vmc.node_kinematics(model, data).jacobian
    eps = 1e-6
    for i, site in enumerate(vmc.site_ids):
        reference = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, reference, None, int(site))
        np.testing.assert_allclose(jac[3 * i : 3 * i + 3], reference, atol=1e-12)
        fd = np.zeros((3, model.nv))
        probe = mujoco.MjData(model)
        for j in range(model.nv):
            for sign in (1, -1):
                probe.qpos[:] = q
                probe.qpos[j] += sign * eps
                mujoco.mj_kinematics(model, probe)
                fd[:, j] += sign * probe.site_xpos[site] / (2 * eps)
        np.testing.assert_allclose(jac[3 * i : 3 * i + 3], fd, atol=1e-7)


def test_torque_equals_hand_computation():
    # q = 0 and joint 2 at 0: the arm stands straight up; hand-compute tau = sum w_i J_i^T F_i.
    q = np.zeros(7)
    q[3] = -0.5  # keep joint 4 inside its range
    qvel = np.array([0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.2])
    scene = _scene_at(q, qvel)
    model, data = scene.model, scene.data
    config = NodeConfiguration.parse("4-6-E")
    vmc = VirtualModelController.compile(model, config, np.full(7, 1e6))
    gains = VMCGains(np.array([100.0, 200.0, 300.0]), np.array([10.0, 20.0, 30.0]),
                     np.array([0.4, 0.25]))
    target = np.array([0.5, 0.1, 0.3])
    out = vmc(model, data, gains, target)
    weights = [0.4 * 0.75, 0.4 * 0.25, 0.6]  # w4 = a(1-b), w6 = a b, wE = 1 - a
    expected = np.zeros(7)
    for site, kp, kd, w in zip(config.sites, [100, 200, 300], [10, 20, 30], weights,
                               strict=True):
        jac = np.zeros((3, 7))
        mujoco.mj_jacSite(model, data, jac, None, model.site(site).id)
        force = kp * (target - data.site(site).xpos) - kd * (jac @ qvel)
        expected += w * jac.T @ force
    np.testing.assert_allclose(out.weights, weights)
    np.testing.assert_allclose(out.task_torque_nm, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.torque_nm, expected + data.qfrc_gravcomp, atol=1e-12)


def test_gravity_torque_is_mujoco_gravity_at_rest():
    rng = np.random.default_rng(5)
    for _ in range(5):
        scene = _scene_at(rng.uniform(panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD))
        mujoco.mj_forward(scene.model, scene.data)  # qfrc_bias at zero velocity = gravity
        np.testing.assert_allclose(scene.data.qfrc_gravcomp, scene.data.qfrc_bias, atol=1e-10)


@pytest.mark.parametrize("q", [
    panda.READY_POSE_RAD,
    np.array([0.8, 0.3, -0.5, -1.8, 0.4, 2.2, -0.3]),
    np.array([-1.2, -0.9, 1.0, -2.6, -1.5, 1.0, 1.2]),
])
def test_gravity_compensation_alone_holds_pose(q):
    scene = _scene_at(q)
    model, data = scene.model, scene.data
    vmc = VirtualModelController.compile(model, NodeConfiguration.parse("4-6-E"),
                                         scene.torque_limit_nm)
    zero = VMCGains(np.zeros(3), np.zeros(3), np.array([0.3, 0.5]))
    start = data.site("ee").xpos.copy()
    for _ in range(480):  # 2 s at 240 Hz
        out = vmc(model, data, zero, scene.target_m)
        assert not scene.step(out.task_torque_nm).unstable
    assert np.linalg.norm(data.site("ee").xpos - start) < 1e-3


@pytest.mark.parametrize("preset", ["paper", "franka"])
def test_torques_never_exceed_limits_and_equal_what_the_arm_feels(preset):
    scene = Scene(torque_limit=preset, n_obstacles=0)
    scene.reset(Scenario(tuple(panda.READY_POSE_RAD), (0.6, 0.3, 0.2)))
    model, data = scene.model, scene.data
    config = NodeConfiguration.parse("4-6-E")
    vmc = VirtualModelController.compile(model, config, scene.torque_limit_nm)
    box = GainBox(config)
    rng = np.random.default_rng(0)
    limit = panda.torque_limits_nm(preset)
    saturated = 0
    for _ in range(300):
        gains = box.to_gains(rng.choice([-1.0, 1.0], size=box.action_dim))
        out = vmc(model, data, gains, scene.target_m)
        assert np.all(np.abs(out.torque_nm) <= limit + 1e-9)
        saturated += np.any(np.abs(out.torque_nm) >= limit - 1e-9)
        scene.step(out.task_torque_nm)
        # MuJoCo applied tau_task + tau_g clamped to the limit: exactly the controller's tau
        np.testing.assert_allclose(data.qfrc_actuator, out.torque_nm, atol=1e-9)
    assert saturated > 0  # the limit was actually exercised


def test_weights_follow_the_paper():
    four = NodeConfiguration.parse("4-6-E")
    np.testing.assert_allclose(four.weights([0.3, 0.5]), [0.15, 0.15, 0.7])
    np.testing.assert_allclose(four.weights([1.0, 1.0]), [0.0, 1.0, 0.0])
    np.testing.assert_allclose(NodeConfiguration.parse("6-E").weights([0.3]), [0.3, 0.7])
    np.testing.assert_allclose(NodeConfiguration.parse("E").weights([]), [1.0])
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = four.weights(rng.uniform(size=2))
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["", "4-7-E", "E-6", "6-6-E", "foo"])
def test_unknown_configurations_are_rejected(name):
    with pytest.raises(ValueError, match="configuration"):
        NodeConfiguration.parse(name)


def test_gain_box_round_trip_and_rejections():
    box = GainBox(NodeConfiguration.parse("4-6-E"))
    action = np.linspace(-1, 1, 8)
    np.testing.assert_allclose(box.to_action(box.to_gains(action)), action, atol=1e-12)
    with pytest.raises(ValueError, match="outside the action box"):
        box.to_action(VMCGains(np.full(3, 1e5), np.full(3, 10.0), np.array([0.5, 0.5])))
    with pytest.raises(ValueError, match=">= 0"):
        VMCGains(np.array([-1.0, 1, 1]), np.ones(3), np.array([0.5, 0.5])).validate(
            box.configuration)
    with pytest.raises(ValueError, match="finite"):
        box.to_gains(np.array([np.nan] * 8))
    with pytest.raises(ValueError, match="low < high"):
        GainBox(box.configuration, stiffness_range_n_per_m=(10.0, 5.0))


def test_log_gain_scale_maps_action_steps_onto_gain_ratios():
    config = NodeConfiguration.parse("4-6-E")
    box = GainBox(config, gain_scale="log")
    gains = box.to_gains(np.zeros(8))
    np.testing.assert_allclose(gains.stiffness_n_per_m, np.sqrt(20.0 * 1500.0))
    np.testing.assert_allclose(gains.damping_n_s_per_m, np.sqrt(2.0 * 120.0))
    np.testing.assert_allclose(gains.coordination, 0.5)  # the coordination stays affine
    ratios = [box.to_gains(np.full(8, a)).stiffness_n_per_m[0] for a in (-1.0, -0.5, 0.0, 0.5)]
    np.testing.assert_allclose(np.diff(np.log(ratios)), np.log(1500.0 / 20.0) / 4)
    action = np.linspace(-1, 1, 8)
    np.testing.assert_allclose(box.to_action(box.to_gains(action)), action, atol=1e-12)
    with pytest.raises(ValueError, match="low > 0"):
        GainBox(config, damping_range_n_s_per_m=(0.0, 10.0), gain_scale="log")
    with pytest.raises(ValueError, match="gain_scale"):
        GainBox(config, gain_scale="cubic")


def test_a_batch_of_actions_maps_as_each_action_does():
    for name in ("E", "4-6-E"):
        box = GainBox(NodeConfiguration.parse(name), gain_scale="log")
        actions = np.random.default_rng(0).uniform(-1.3, 1.3, (50, box.action_dim))
        expected = np.empty_like(actions)
        for i, action in enumerate(actions):
            box.fill(action, expected[i])
        np.testing.assert_allclose(box.fill_many(actions), expected, rtol=1e-12)
