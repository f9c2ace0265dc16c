"""Compliant obstacles push back with k * delta in N/m, on the arm's own geometry."""

import mujoco
import numpy as np
import pytest

from avmc.robot.contact import (
    ContactGeoms,
    ObstacleSet,
    apply_obstacle_forces,
    capsule_sphere_penetration,
)
from avmc.robot.kinematics import DataViews
from avmc.robot.scenario import CompliantSphere, Scenario
from avmc.robot.scene import ARM_CONTACT_GEOMS, Scene

LEVER_M = 1.0
PROBE_RADIUS_M = 0.02
OBSTACLE_RADIUS_M = 0.05

PROBE_XML = f"""
<mujoco>
  <option timestep="0.004166666666666667" gravity="0 0 0"/>
  <worldbody>
    <body name="arm">
      <joint name="hinge" type="hinge" axis="0 0 1" damping="2"/>
      <geom type="capsule" fromto="0 0 0 {LEVER_M / 2} 0 0" size="0.01" mass="0.1"
            contype="0" conaffinity="0"/>
      <geom name="probe" type="sphere" pos="{LEVER_M} 0 0" size="{PROBE_RADIUS_M}" mass="1"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("stiffness", [300.0, 1500.0, 5000.0])
def test_probe_pressed_into_obstacle_feels_k_delta(stiffness):
    """A probe on a 1 m lever pressed with a constant 10 N settles where k * delta = 10 N."""
    model = mujoco.MjModel.from_xml_string(PROBE_XML)
    data = mujoco.MjData(model)
    geoms = ContactGeoms.from_model(model, [model.geom("probe").id])
    center = np.array([LEVER_M, PROBE_RADIUS_M + OBSTACLE_RADIUS_M, 0.0])  # just touching
    obstacles = ObstacleSet.from_spheres(
        [CompliantSphere(tuple(center), OBSTACLE_RADIUS_M, stiffness, 2 * np.sqrt(stiffness))]
    )
    push_n = 10.0
    force = 0.0
    views = DataViews.of(data)
    mujoco.mj_step1(model, data)
    for _ in range(2400):  # 10 s
        data.qfrc_applied[:] = push_n * LEVER_M  # torque that pushes the probe toward +y
        force = apply_obstacle_forces(views, geoms, obstacles, data.qfrc_applied)
        mujoco.mj_step2(model, data)
        mujoco.mj_step1(model, data)
    assert abs(data.qvel[0]) < 1e-6  # at rest
    probe = data.geom_xpos[model.geom("probe").id]
    delta = PROBE_RADIUS_M + OBSTACLE_RADIUS_M - np.linalg.norm(probe - center)
    assert delta > 0
    # what the probe feels (torque balance at rest) against k * delta, within 10 %
    assert stiffness * delta == pytest.approx(push_n, rel=0.10)
    assert force == pytest.approx(push_n, rel=0.10)


def test_penetration_agrees_with_mujoco_geom_distance():
    scene = Scene(n_obstacles=1)
    rng = np.random.default_rng(1)
    model, data = scene.model, scene.data
    obstacle_geom = model.geom("obstacle0_geom").id
    fromto = np.zeros(6)
    checked = 0
    for _ in range(40):
        q = np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785]) + rng.normal(0, 0.3, 7)
        hand = scene.data.site("ee").xpos if checked else np.array([0.3, 0.0, 0.5])
        center = hand + rng.normal(0, 0.08, 3)
        scene.reset(Scenario(tuple(q), (0.5, 0, 0.4),
                             (CompliantSphere(tuple(center), 0.05, 1000.0, 10.0),)))
        for name in ARM_CONTACT_GEOMS:
            g = model.geom(name).id
            axis = data.geom_xmat[g].reshape(3, 3)[:, 2].copy()
            half = model.geom_size[g, 1]
            normal = np.zeros(3)
            depth = capsule_sphere_penetration(data.geom_xpos[g], axis, half, model.geom_size[g, 0],
                                               center, 0.05, normal)
            reference = mujoco.mj_geomDistance(model, data, g, obstacle_geom, 1.0, fromto)
            if reference < 1.0:
                assert -depth == pytest.approx(reference, abs=1e-9)
                checked += 1
    assert checked > 20


def test_no_obstacles_no_force():
    scene = Scene(n_obstacles=1)
    scene.reset(Scenario((0, -0.785, 0, -2.356, 0, 1.571, 0.785), (0.5, 0, 0.4)))
    qfrc = np.zeros(7)
    assert apply_obstacle_forces(scene.views, scene.contact_geoms, scene.obstacles, qfrc) == 0.0
    assert not qfrc.any()


TWO_CAPSULES_XML = f"""
<mujoco>
  <option timestep="0.004166666666666667" gravity="0 0 0"/>
  <worldbody>
    <body name="arm">
      <joint name="hinge" type="hinge" axis="0 0 1" damping="2"/>
      <geom type="capsule" fromto="0 0 0 {LEVER_M / 2} 0 0" size="0.01" mass="0.1"
            contype="0" conaffinity="0"/>
      <geom name="first" type="capsule" fromto="{LEVER_M - 0.1} 0 0 {LEVER_M + 0.02} 0 0"
            size="{PROBE_RADIUS_M}" mass="0.5" contype="0" conaffinity="0"/>
      <geom name="second" type="capsule" fromto="{LEVER_M - 0.02} 0 0 {LEVER_M + 0.1} 0 0"
            size="{PROBE_RADIUS_M}" mass="0.5" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def _pressed(xml: str, names: list[str], center: np.ndarray, stiffness: float = 1500.0):
    """Push a lever with 10 N against a sphere until it rests; (F_rep, k * depth)."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    geoms = ContactGeoms.from_model(model, [model.geom(n).id for n in names])
    obstacles = ObstacleSet.from_spheres(
        [CompliantSphere(tuple(center), OBSTACLE_RADIUS_M, stiffness, 2 * np.sqrt(stiffness))])
    views = DataViews.of(data)
    mujoco.mj_step1(model, data)
    per_obstacle = np.zeros((1, 3))
    for _ in range(2400):
        data.qfrc_applied[:] = 10.0 * LEVER_M
        force = apply_obstacle_forces(views, geoms, obstacles, data.qfrc_applied, per_obstacle)
        mujoco.mj_step2(model, data)
        mujoco.mj_step1(model, data)
    return force, per_obstacle[0]


def test_one_sphere_pressed_where_two_capsules_overlap_is_counted_once():
    """The capsules overlap around x = 1 m; the sphere meets one surface there, not two."""
    center = np.array([LEVER_M, PROBE_RADIUS_M + OBSTACLE_RADIUS_M, 0.0])
    both, vector = _pressed(TWO_CAPSULES_XML, ["first", "second"], center)
    single, _ = _pressed(TWO_CAPSULES_XML, ["first"], center)
    assert both == pytest.approx(10.0, rel=0.10)  # k * delta balances the 10 N push once
    assert both == pytest.approx(single, rel=0.02)
    np.testing.assert_allclose(np.linalg.norm(vector), both)
    assert vector[1] < 0  # the obstacle pushes the arm back, toward -y


SIDE_BY_SIDE_XML = """
<mujoco>
  <worldbody>
    <body name="arm">
      <joint type="hinge" axis="0 0 1"/>
      <geom name="upper" type="capsule" fromto="0.9 0 0.03 1.1 0 0.03" size="0.02" mass="1"/>
      <geom name="lower" type="capsule" fromto="0.9 0 -0.03 1.1 0 -0.03" size="0.02" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_two_separate_contacts_of_one_sphere_both_count():
    """Two parallel capsules 6 cm apart touch the sphere in two places: two contacts."""
    model = mujoco.MjModel.from_xml_string(SIDE_BY_SIDE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_step1(model, data)
    obstacles = ObstacleSet.from_spheres(
        [CompliantSphere((1.0, 0.06, 0.0), 0.05, 1000.0, 0.0)])
    forces = {}
    for names in (("upper",), ("upper", "lower")):
        geoms = ContactGeoms.from_model(model, [model.geom(n).id for n in names])
        out = np.zeros((1, 3))
        forces[names] = apply_obstacle_forces(DataViews.of(data), geoms, obstacles,
                                              np.zeros(1), out)
        np.testing.assert_allclose(np.linalg.norm(out[0]), forces[names])
    one, both = forces[("upper",)], forces[("upper", "lower")]
    assert one > 0 and both > 1.5 * one  # the z parts cancel, the y parts add
