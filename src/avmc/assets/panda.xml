<!--
  Franka Emika Panda arm with a rigid Franka Hand, written for avmc from published numbers.

  Kinematics: Franka's modified (Craig) DH table, as published in the Franka Control Interface
    documentation ("Robot and interface specifications", frankaemika.github.io/docs/control_parameters):
      joint  a [m]    d [m]   alpha [rad]
      1      0        0.333   0
      2      0        0       -pi/2
      3      0        0.316   pi/2
      4      0.0825   0       pi/2
      5     -0.0825   0.384   -pi/2
      6      0        0       pi/2
      7      0.088    0       pi/2
      flange 0        0.107   0
    A DH row (a, d, alpha) becomes a child body with pos = (a, -d sin(alpha), d cos(alpha)) and
    quat = rotation about x by alpha; each joint is a hinge about the body's z axis. The test
    tests/test_panda_model.py checks this file against the DH product to 1e-6 m.
  Joint limits: the same Franka page (position [rad]; velocity 2.175 rad/s for joints 1-4 and
    2.61 rad/s for 5-7, enforced by avmc's instability check, not by MuJoCo).
  Inertial parameters of links 1-7: Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, "Dynamic
    Identification of the Franka Emika Panda Robot With Retrieval of Feasible Parameters Using
    Penalty-Based Optimization", IEEE RA-L 4(4), 2019 (mass [kg], centre of mass [m] and inertia
    [kg m^2] about the centre of mass, in the link frame: Ixx Iyy Izz Ixy Ixz Iyz).
  Link 0 inertia and the hand: franka_ros franka_description (CAD estimates); the Franka Hand weighs
    0.73 kg plus two 0.015 kg fingers, fixed here (a rigid hand). The hand is mounted on the flange
    rotated by -pi/4 about its z axis; the tool centre point (site "ee") lies 0.1034 m beyond the
    flange along z (Franka's default end-effector frame for the Franka Hand).
  Reflected rotor inertia (armature): the values Franka publishes for the FR3 drives (0.606, 0.606,
    0.462, 0.462, 0.206, 0.206, 0.206 kg m^2); the Panda's drives are of the same family.
  Joint viscous damping 0.1 N m s/rad: not identified; a small friction the controller does not know.
  Geometry: primitive capsules that envelope each link (radii 3-7 cm), for contact with the compliant
    obstacles and for rendering. No meshes.
  Actuators: one torque motor per joint, gear 1, receiving the VMC task torque. Every arm body has
    gravcomp="1" and every joint actuatorgravcomp="true": MuJoCo computes the gravity torque tau_g
    (data.qfrc_gravcomp), adds it to the motor command, and clamps the joint total to the joint's
    actuatorfrcrange, which avmc.robot.scene sets from the torque-limit preset ("paper": +-120 N m;
    "franka": 87 N m joints 1-4, 12 N m joints 5-7). That is the paper's eq. 4,
    tau = clip(tau_task + tau_g, -tau_max, tau_max), carried out by the simulator.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004166666666666667" integrator="Euler"/>

  <default>
    <joint axis="0 0 1" damping="0.1" actuatorgravcomp="true" actuatorfrcrange="-120 120"/>
    <geom type="capsule" contype="0" conaffinity="1" condim="3" rgba="0.92 0.92 0.95 1" group="1"/>
    <motor ctrllimited="false"/>
    <site group="3" size="0.01" rgba="1 0.5 0 1"/>
  </default>

  <worldbody>
    <body name="link0" gravcomp="1" pos="0 0 0">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom name="link0_geom" fromto="0 0 0.03 0 0 0.15" size="0.07" conaffinity="0"/>
      <body name="link1" gravcomp="1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973" armature="0.605721456"/>
        <geom name="link1_geom" fromto="0 0 -0.19 0 0 -0.03" size="0.065" conaffinity="0"/>
        <body name="link2" gravcomp="1" pos="0 0 0" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" range="-1.7628 1.7628" armature="0.605721456"/>
          <geom name="link2_geom" fromto="0 0 -0.06 0 -0.18 0" size="0.065"/>
          <body name="link3" gravcomp="1" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" range="-2.8973 2.8973" armature="0.462474144"/>
            <geom name="link3_geom" fromto="0 0 -0.13 0.0825 0 0" size="0.06"/>
            <body name="link4" gravcomp="1" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" range="-3.0718 -0.0698" armature="0.462474144"/>
              <site name="link4_origin" pos="0 0 0"/>
              <geom name="link4_geom" fromto="0 0 0 -0.0825 0.12 0" size="0.06"/>
              <body name="link5" gravcomp="1" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" range="-2.8973 2.8973" armature="0.205544064"/>
                <geom name="link5_geom" fromto="0 0.01 -0.26 0 0.01 -0.03" size="0.05"/>
                <body name="link6" gravcomp="1" pos="0 0 0" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" range="-0.0175 3.7525" armature="0.205544064"/>
                  <site name="link6_origin" pos="0 0 0"/>
                  <geom name="link6_geom" fromto="0 0 0 0.088 0 0" size="0.05"/>
                  <body name="link7" gravcomp="1" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" range="-2.8973 2.8973" armature="0.205544064"/>
                    <geom name="link7_geom" fromto="0 0 -0.03 0 0 0.09" size="0.045"/>
                    <body name="hand" gravcomp="1" pos="0 0 0.107" quat="0.9238795325 0 0 -0.3826834324">
                      <inertial pos="-0.01 0 0.03" mass="0.76" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_geom" fromto="0 -0.075 0.035 0 0.075 0.035" size="0.03"/>
                      <geom name="finger_left_geom" fromto="0 0.018 0.065 0 0.018 0.1" size="0.011"/>
                      <geom name="finger_right_geom" fromto="0 -0.018 0.065 0 -0.018 0.1" size="0.011"/>
                      <site name="ee" pos="0 0 0.1034"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor1" joint="joint1"/>
    <motor name="motor2" joint="joint2"/>
    <motor name="motor3" joint="joint3"/>
    <motor name="motor4" joint="joint4"/>
    <motor name="motor5" joint="joint5"/>
    <motor name="motor6" joint="joint6"/>
    <motor name="motor7" joint="joint7"/>
  </actuator>
</mujoco>
