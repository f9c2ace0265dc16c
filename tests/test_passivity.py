"""The passivity filter: energy bound under adversarial gains, transparency for constant gains."""

import mujoco
import numpy as np
import pytest

from avmc.control.vmc import spring_energy
from avmc.envs.reach import ReachEnv
from avmc.robot.scenario import sample_scenarios


def system_energy_j(env: ReachEnv) -> float:
    """Kinetic energy of the arm + energy of the virtual springs + the tank (gravity is
    compensated, so it stores nothing)."""
    model, data = env.scene.model, env.scene.data
    m_qdot = np.zeros(model.nv)
    mujoco.mj_mulM(model, data, m_qdot, data.qvel)
    gains = env.last_gains
    weights = env.configuration.weights(gains.coordination)
    springs = spring_energy(weights, gains.stiffness_n_per_m, env.references_m,
                            env.nodes.position_m)
    tank = env.tank.energy_j if env.tank is not None else 0.0
    return 0.5 * data.qvel @ m_qdot + springs + tank


def adversarial_run(safety_filter: str, sequence: str, seed: int = 0, steps: int = 600):
    """(initial energy, largest energy, saturated steps) under an adversarial gain sequence.

    No obstacles, so no external work (joint damping only dissipates)."""
    env = ReachEnv(n_obstacles=0, torque_limit="franka", safety_filter=safety_filter)
    scenario = sample_scenarios(1, seed, "eval", env.distribution)[0]
    env.reset(seed=seed, options={"scenario": scenario})
    rng = np.random.default_rng(seed)
    n, k = env.action_space.shape[0], env.configuration.n_nodes
    soft = -np.ones(n)
    soft[2 * k :] = 0.0  # Kp 20 N/m, Kd 2 N s/m, alpha = beta = 0.5
    env.step(soft.astype(np.float32))
    initial = largest = system_energy_j(env)
    saturated = 0
    for _ in range(steps):
        if sequence == "random":
            action = rng.uniform(-1.0, 1.0, n)
        else:  # pumping: stiff while the spring is stretched (moving away or at rest), soft else
            stretch = env.scene.target_m - env.nodes.position_m[-1]
            action = soft.copy()
            action[:k] = 1.0 if stretch @ env.nodes.velocity_m_s[-1] <= 0.0 else -1.0
        env.step(action.astype(np.float32))
        saturated += np.any(np.abs(env.last_torque_nm) >= env.scene.torque_limit_nm - 1e-9)
        largest = max(largest, system_energy_j(env))
    return initial, largest, saturated


@pytest.mark.parametrize("sequence", ["random", "pump"])
@pytest.mark.parametrize("seed", [0, 1])
def test_with_the_tank_energy_never_exceeds_its_initial_value(sequence, seed):
    initial, largest, saturated = adversarial_run("tank", sequence, seed)
    assert saturated == 0  # the bound is for the unsaturated law; here it never saturates
    assert largest <= initial * 1.005 + 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_without_the_filter_pumping_injects_energy(seed):
    initial, largest, _ = adversarial_run("none", "pump", seed)
    assert largest > 5.0 * initial


def test_constant_gains_pass_unchanged():
    scenario = sample_scenarios(1, 3, "eval", ReachEnv().distribution)[0]
    action = np.array([0.2, -0.3, 0.5, 0.1, 0.0, -0.2, 0.4, 0.6], dtype=np.float32)
    errors = {}
    for safety_filter in ("none", "tank"):
        env = ReachEnv(safety_filter=safety_filter)
        env.reset(options={"scenario": scenario})
        trace = []
        for _ in range(300):
            _, _, _, _, info = env.step(action)
            trace.append(info["error_m"])
            assert not info.get("filter_active", False)
        errors[safety_filter] = np.array(trace)
    np.testing.assert_array_equal(errors["none"], errors["tank"])


def test_stiffness_rate_limit_and_logged_figures():
    env = ReachEnv(safety_filter="tank", tank={"stiffness_rate_n_per_m_s": 2400.0,
                                                "initial_energy_j": 100.0,
                                                "max_energy_j": 100.0})
    env.reset(seed=0)
    n, k = env.action_space.shape[0], env.configuration.n_nodes
    env.step(-np.ones(n, dtype=np.float32))
    before = env.last_gains.stiffness_n_per_m.copy()
    stiffer = np.ones(n, dtype=np.float32)
    stiffer[2 * k :] = -1.0  # alpha stays 0: the end-effector's stretched spring gets stiffer
    _, _, _, _, info = env.step(stiffer)
    step = 2400.0 * env.scene.timestep_s  # 10 N/m per step
    np.testing.assert_allclose(env.last_gains.stiffness_n_per_m - before, step)
    assert info["filter_active"] and info["tank_energy_j"] < 100.0
    assert info["filter_refused_j"] == 0.0  # the tank could pay; only the rate limit acted


# ----------------------------------------------------------------------------- disturbances
def _final_error(**config) -> float:
    from avmc.evaluation.fixed_gains import hand_tuned_action

    env = ReachEnv(**config)
    scenario = sample_scenarios(1, 2, "eval", env.distribution)[0]
    env.reset(seed=0, options={"scenario": scenario})
    action = hand_tuned_action(env.gain_box).astype(np.float32)
    for _ in range(600):
        _, _, terminated, _, info = env.step(action)
        assert not terminated
    return info["error_m"]


def test_disturbances_act_on_the_arm():
    calm = _final_error(configuration="E", n_obstacles=0)
    payload = _final_error(configuration="E", n_obstacles=0, disturbances={"payload_kg": 2.0})
    # 2 kg uncompensated on the 300 N/m end-effector spring sags ~ 2 * 9.81 / 300 = 6.5 cm
    assert payload > calm + 0.03
    friction = _final_error(configuration="E", n_obstacles=0,
                            disturbances={"joint_friction_nm": 3.0})
    assert friction > calm + 0.005  # dry friction leaves a steady-state error
    pushed = _final_error(configuration="E", n_obstacles=0,
                          disturbances={"push_impulse_n_s": 3.0})
    assert pushed != calm


def test_sensor_noise_reaches_the_observation_not_the_metrics():
    env = ReachEnv(disturbances={"position_noise_m": 0.01, "velocity_noise_m_s": 0.1})
    obs, info = env.reset(seed=0)
    true = env.scene.target_m - env.scene.data.site_xpos[env.vmc.site_ids[-1]]
    assert np.linalg.norm(obs[24:27] - true) > 1e-4  # the measured error is noisy
    assert info["error_m"] == pytest.approx(np.linalg.norm(true))  # the metric is not


def test_robustness_command_sweeps_every_disturbance(tmp_path, capsys):
    import csv

    from avmc.cli import main

    out = tmp_path / "robust"
    assert main(["robustness", "--controller", "hand-tuned", "--config", "4-6-E",
                 "--episodes", "2", "--filters", "none", "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "robustness.csv").open()))
    assert len(rows) == 20 and (out / "robustness.png").exists()  # 5 disturbances x 4 levels
    payload = {float(r["level"]): float(r["final_error_m"]) for r in rows
               if r["disturbance"] == "payload_kg"}
    assert payload[2.0] > payload[0.0] + 0.02  # an uncompensated 2 kg makes the hand sag
    assert "payload (kg)" in (out / "robustness.md").read_text()
    assert "actuation delay (physics steps)" in (out / "robustness.md").read_text()
    assert main(["robustness", "--filters", "tank,lol", "--out", str(out)]) == 2
