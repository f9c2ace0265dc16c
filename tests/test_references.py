"""Node references, the readings of eq. 1: where each node's spring pulls, in the controller
and in the observation."""

import numpy as np
import pytest

from avmc.control.references import NODE_REFERENCES
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.robot.scenario import sample_scenarios


@pytest.mark.parametrize("reading", NODE_REFERENCES)
@pytest.mark.parametrize("configuration", ["E", "6-E", "4-6-E"])
def test_observation_error_blocks_are_reference_minus_position(reading, configuration):
    env = ReachEnv(configuration=configuration, node_reference=reading)
    scenario = sample_scenarios(1, 3)[0]
    obs, _ = env.reset(options={"scenario": scenario})
    layout = ObservationLayout(env.configuration.n_nodes)
    rng = np.random.default_rng(0)
    for _ in range(40):
        for i, site in enumerate(env.vmc.site_ids):
            position = env.scene.data.site_xpos[site]
            np.testing.assert_allclose(obs[layout.error(i)], env.references_m[i] - position,
                                       atol=1e-6)
        np.testing.assert_allclose(env.references_m[-1], scenario.target_m)  # E: the target
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))


def test_shared_pulls_every_node_to_the_target_by_eq_2():
    """Literal eq. 2 with p_tar for every node: F_i = Kp_i (p_tar - p_i) - Kd_i pdot_i."""
    env = ReachEnv(configuration="4-6-E", node_reference="shared")
    scenario = sample_scenarios(1, 4)[0]
    env.reset(options={"scenario": scenario})
    action = np.array([0.2, -0.4, 0.6, -0.1, 0.3, 0.5, 0.4, 0.7], dtype=np.float32)
    for _ in range(30):
        env.step(action)
    gains, target = env.gain_box.to_gains(action), np.array(scenario.target_m)
    nodes = env.nodes
    out = env.vmc.torque(nodes, gains, env.references_m, env.scene.views.qfrc_gravcomp)
    for i in range(3):
        expected = (gains.stiffness_n_per_m[i] * (target - nodes.position_m[i])
                    - gains.damping_n_s_per_m[i] * nodes.velocity_m_s[i])
        np.testing.assert_allclose(out.node_force_n[i], expected, rtol=1e-12, atol=1e-12)


def test_posture_springs_links_to_their_start_positions():
    env = ReachEnv(configuration="4-6-E", node_reference="posture")
    env.reset(seed=1)
    start = env.scene.data.site_xpos[env.vmc.site_ids].copy()
    np.testing.assert_allclose(env.references_m[:2], start[:2])
    np.testing.assert_allclose(env.references_m[2], env.scene.target_m)


def test_ik_references_are_where_links_are_when_the_hand_reaches():
    env = ReachEnv(configuration="4-6-E", node_reference="ik")
    env.reset(seed=2)
    # holding the arm in the IK configuration: every spring is relaxed at once
    import mujoco

    from avmc.robot.kinematics import reach_configuration

    scratch = mujoco.MjData(env.scene.model)
    q = reach_configuration(env.scene.model, scratch, int(env.vmc.site_ids[-1]),
                            env.scene.target_m, np.array(env.scene.data.qpos))
    obs = env.set_state(q, np.zeros(7))
    layout = ObservationLayout(3)
    for i in range(3):
        assert np.linalg.norm(obs[layout.error(i)]) < 1e-3


def test_an_unknown_reading_is_one_clear_error(capsys):
    with pytest.raises(InputError) as err:
        ReachEnv(node_reference="elbow")
    message = str(err.value)
    assert "\n" not in message and "node_reference" in message
    assert all(name in message for name in NODE_REFERENCES)
    from avmc.cli import main

    assert main(["eval", "--node-reference", "elbow", "--out", "x"]) == 2
    line = capsys.readouterr().err
    assert line.count("\n") == 1 and all(name in line for name in NODE_REFERENCES)
