"""The shipped MJCF equals Franka's published kinematics and limits."""

import mujoco
import numpy as np
import pytest

from avmc.robot import panda
from avmc.robot.scene import Scene


@pytest.fixture(scope="module")
def model_data():
    model = mujoco.MjModel.from_xml_string(panda.panda_xml())
    return model, mujoco.MjData(model)


def _configurations():
    rng = np.random.default_rng(7)
    random = rng.uniform(panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD, size=(50, panda.N_JOINTS))
    return [panda.READY_POSE_RAD, *random]


def test_forward_kinematics_equals_dh(model_data):
    model, data = model_data
    for q in _configurations():
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        frames = panda.dh_frames(q)
        for i in range(1, 8):
            body = model.body(f"link{i}").id
            np.testing.assert_allclose(data.xpos[body], frames[i - 1][:3, 3], atol=1e-6)
            np.testing.assert_allclose(data.xmat[body].reshape(3, 3), frames[i - 1][:3, :3],
                                       atol=1e-6)
        np.testing.assert_allclose(data.site("ee").xpos, frames[8][:3, 3], atol=1e-6)
        np.testing.assert_allclose(data.xpos[model.body("hand").id], frames[7][:3, 3], atol=1e-6)


def test_ready_pose_tool_centre_point(model_data):
    model, data = model_data
    data.qpos[:] = panda.READY_POSE_RAD
    mujoco.mj_kinematics(model, data)
    # Franka's ready pose puts the hand's TCP about 0.307 m ahead of and 0.487 m above the base.
    np.testing.assert_allclose(data.site("ee").xpos, [0.30689, 0.0, 0.48688], atol=1e-4)
    # the TCP lies 0.1034 m beyond the flange along the flange z axis
    flange = panda.dh_frames(panda.READY_POSE_RAD)[7]
    np.testing.assert_allclose(data.site("ee").xpos, flange[:3, 3] + 0.1034 * flange[:3, 2],
                               atol=1e-9)


def test_joint_limits_and_masses(model_data):
    model, _ = model_data
    np.testing.assert_allclose(model.jnt_range[:, 0], panda.JOINT_LOWER_RAD)
    np.testing.assert_allclose(model.jnt_range[:, 1], panda.JOINT_UPPER_RAD)
    link_mass = [model.body(f"link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(link_mass, [4.970684, 0.646926, 3.228604, 3.587895, 1.225946,
                                           1.666555, 0.735522])
    assert model.body("hand").mass[0] == pytest.approx(0.76)
    assert model.nu == 7
    assert all(model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)


@pytest.mark.parametrize("preset", ["paper", "franka"])
def test_torque_limit_presets(preset):
    scene = Scene(torque_limit=preset)
    expected = panda.torque_limits_nm(preset)
    np.testing.assert_allclose(scene.model.jnt_actfrcrange[:, 1], expected)
    np.testing.assert_allclose(scene.model.jnt_actfrcrange[:, 0], -expected)


def test_unknown_torque_preset():
    with pytest.raises(ValueError, match="allowed: paper, franka"):
        panda.torque_limits_nm("huge")
