"""Certificate checks: known answers on hand-made systems, the energy candidates on the arm, a
planted violation in a broken critic, and the counterexample-guided critic training."""

from pathlib import Path

import numpy as np
import pytest

from avmc.envs.config import EnvConfig
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import ReachEnv
from avmc.evaluation.fixed_gains import hand_tuned_action
from avmc.rl.certificate import (
    ENERGY_TOLERANCE_J,
    check_certificate,
    search_counterexamples,
)

LAYOUT = ObservationLayout(3)
POSITION, ERROR = LAYOUT.position(-1), LAYOUT.error(-1)
CENTER, SIGMA = np.array([0.35, 0.0, 0.45]), 0.05


# ----------------------------------------------------------------------------- hand-made systems
DT, K, D = 0.01, 4.0, 1.0  # a damped oscillator x'' = -K x - D v (semi-implicit Euler)


def damped(state):
    x, v = state
    v = v + DT * (-K * x - D * v)
    return np.array([x + DT * v, v])


def unstable(state):  # x'' = +K x: a saddle, it runs away
    x, v = state
    v = v + DT * K * x
    return np.array([x + DT * v, v])


def energy(state):
    x, v = state
    return 0.5 * v * v + 0.5 * K * x * x + 0.1 * x * v  # strict with the small cross term


def delta(step, rate=0.002):  # below DT * the smallest decay rate of V (0.004)
    def violation(state):
        return energy(step(state)) - energy(state) + rate * float(state @ state)
    return violation


def perturb(state, rng):
    return state + rng.normal(0.0, 0.05, 2)


def test_a_known_lyapunov_function_passes_the_checker():
    rng = np.random.default_rng(0)
    starts = [rng.uniform(-1, 1, 2) for _ in range(200)]
    assert all(delta(damped)(s) <= 0.0 for s in starts)
    assert search_counterexamples(delta(damped), perturb, starts[:20], rng) == []


def test_an_unstable_system_fails_with_a_counterexample():
    rng = np.random.default_rng(0)
    starts = [rng.uniform(-1, 1, 2) for _ in range(20)]
    found = search_counterexamples(delta(unstable), perturb, starts, rng)
    assert found and found[0][0] > 0.0
    violation, state = found[0]
    assert delta(unstable)(state) == pytest.approx(violation)


# ----------------------------------------------------------------------------- the arm
def _hand_tuned(env: ReachEnv):
    action = hand_tuned_action(env.gain_box).astype(np.float32)
    return lambda obs: action


def test_the_physical_candidate_decreases_at_constant_gains_without_contact():
    """Stored energy never grows over one step from sampled states (no obstacles, hand-tuned
    gains held): the dampers only dissipate."""
    env_config = {"configuration": "4-6-E", "n_obstacles": 0}
    policy = _hand_tuned(ReachEnv(**env_config))
    report = check_certificate(policy, None, lambda raw: np.zeros(len(raw)),
                               EnvConfig(**env_config), 0.1,
                               rollout_episodes=2, workspace_states=200, counterexamples=3,
                               refine_rounds=5, seed=0)
    physical, strict = report.candidates["physical"], report.candidates["strict"]
    assert "learned" not in report.candidates
    assert report.workspace_region_share > 0.9 and report.rollout_region_share > 0.2
    for energy in (physical, strict):  # the strict energy falls at every in-region state
        assert energy.workspace_rate == 1.0 and energy.rollout_rate == 1.0
        assert energy.rollout_rate_along == 1.0  # constant gains: nothing to charge
        assert energy.counterexamples == []


def test_the_stored_energy_counts_a_payloads_weight():
    """Gravity compensation leaves a payload's weight: its potential m g z is stored energy.
    With it, the energy of an arm at held gains does not rise while the payload drags the hand
    down; without it, the springs' energy rises as they stretch."""
    from avmc.envs.config import Disturbances

    env = ReachEnv(configuration="4-6-E", n_obstacles=0,
                   disturbances=Disturbances(payload_kg=2.0))
    action = hand_tuned_action(env.gain_box).astype(np.float32)
    env.reset(seed=0)
    hand = env._hand
    energies, without = [], []
    for _ in range(300):
        env.step(action)
        energy = env.stored_energy_j()
        weight_j = 2.0 * 9.81 * float(env.scene.data.xipos[hand, 2])
        energies.append(energy)
        without.append(energy - weight_j)
    assert np.max(np.diff(energies)) <= ENERGY_TOLERANCE_J
    assert np.max(np.diff(without)) > 100 * ENERGY_TOLERANCE_J  # the payload's work
    # at rest (no kinetic energy, whose mass differs): the difference is m g z, no more
    no_payload = ReachEnv(configuration="4-6-E", n_obstacles=0)
    no_payload.reset(seed=0)
    no_payload.step(action)
    state = (env.scene.data.qpos.copy(), np.zeros(env.scene.model.nv))
    assert env.stored_energy_j(state=state) - no_payload.stored_energy_j(
        env.last_gains, state=state) == pytest.approx(
            2.0 * 9.81 * env.scene.data.xipos[hand, 2], rel=1e-9)


def test_the_strict_candidate_fails_when_its_cross_term_dominates():
    """eps far above the arm's time constants (5 s): eps d2U/dt2 decides the sign, and the
    check catches it: the condition is not true by construction."""
    env_config = {"configuration": "4-6-E", "n_obstacles": 0}
    policy = _hand_tuned(ReachEnv(**env_config))
    report = check_certificate(policy, None, lambda raw: np.zeros(len(raw)),
                               EnvConfig(**env_config), 0.1,
                               rollout_episodes=2, workspace_states=20, counterexamples=3,
                               refine_rounds=5, cross_time_s=5.0, seed=0)
    assert report.candidates["strict"].rollout_rate < 0.7  # measured: 0.44 (0.02 s: 1.0)
    assert report.candidates["physical"].rollout_rate == 1.0


@pytest.mark.parametrize("safety_filter", ["none", "tank"])
def test_gain_changes_are_charged_along_the_rollout(safety_filter):
    """A policy that pumps its stiffness (stiff, soft, stiff, ...) injects energy between
    steps: at each step's own gains the energy still falls, along the trajectory it does not;
    with the passivity filter the tank pays for it, and V + tank never grows."""
    env_config = {"configuration": "E", "n_obstacles": 0, "safety_filter": safety_filter}
    env = ReachEnv(**env_config)
    stiff, soft = (hand_tuned_action(env.gain_box).astype(np.float32) for _ in range(2))
    stiff[0], soft[0] = 1.0, -1.0
    calls = iter(range(10**6))

    def pumping(obs):
        return stiff if next(calls) % 2 else soft

    report = check_certificate(pumping, None, lambda raw: np.zeros(len(raw)),
                               EnvConfig(**env_config), 0.1,
                               rollout_episodes=1, workspace_states=10, counterexamples=1,
                               refine_rounds=1, seed=0)
    physical = report.candidates["physical"]
    assert physical.rollout_rate == 1.0
    if safety_filter == "none":
        assert physical.rollout_rate_along < 0.75  # measured: 0.52
    else:
        assert physical.rollout_rate_along >= 0.99  # measured: 1.0


def healthy(obs):
    return 100.0 * (obs[:, ERROR] ** 2).sum(1)


def broken(obs):  # a bump that rises toward CENTER: moving toward it violates the descent
    return healthy(obs) + 500.0 * np.exp(-((obs[:, POSITION] - CENTER) ** 2).sum(1) / SIGMA**2)


def cost(obs):
    return (obs[:, ERROR] ** 2).sum(1) / 0.09


def check(critic):
    policy = _hand_tuned(ReachEnv())
    return check_certificate(policy, critic, cost, EnvConfig(configuration="4-6-E"), 0.1,
                             rollout_episodes=2, workspace_states=300, seed=0)


@pytest.mark.slow
def test_counterexample_search_finds_the_planted_violation():
    report, reference = check(broken), check(healthy)
    found = report.candidates["learned"].counterexamples
    assert found and reference.candidates["learned"].counterexamples
    for c in found[:5]:  # found where it was planted ...
        assert np.linalg.norm(np.array(c.end_effector_m) - CENTER) < 2 * SIGMA
    # ... and far stronger than anything the healthy critic shows
    assert found[0].violation > 10 * reference.candidates["learned"].counterexamples[0].violation
    assert report.n_workspace_states == 300 and 0.0 <= report.decrease_rate_workspace <= 1.0


@pytest.mark.slow(weight=18)
def test_counterexample_guided_training_lowers_the_violation(tmp_path):
    """A Lyapunov PPO critic trained on its falsifier's counterexamples violates eq. 7 on
    fewer fresh workspace states than the same critic trained on the rollout alone."""
    from avmc.rl.config import build_config
    from avmc.rl.train import build_model, make_vec_env

    rates = {}
    for guided in (False, True):
        config = build_config({
            "algo": "lyapunov-ppo", "total_steps": 2048, "n_envs": 4, "rollout_steps": 1024,
            "batch_size": 256, "n_epochs": 1, "eval_every": 10**9, "seed": 0,
            "env": {"configuration": "E"},
            "lyapunov": {"falsify_every": 1 if guided else 0, "falsify_states": 256,
                         "critic_epochs": 20, "certificate_episodes": 0}})
        model = build_model(config, make_vec_env(config, 0), Path(tmp_path / str(guided)))
        model.tensorboard_log = None
        model.learn(2048)
        for _ in range(15):  # more critic rounds on the same rollout (and new counterexamples)
            if guided:
                model.falsify(256)
            model.train_lyapunov_critic()
        # the same fresh states for both: the share that violates eq. 7
        rates[guided] = model.falsify(512, rng=np.random.default_rng(123), keep=False)
    # measured here: 0.19 against 0.97 (0.90 against 0.99 while the critic was fitted to other
    # steps' targets, before the fix in CHANGELOG.md)
    assert rates[True] < 0.6 * rates[False]


def test_a_critic_of_the_system_state_is_handed_o_and_s():
    """With system_state, the critic gets [o, s] of each state, s the env's system_state at
    that state (here the obstacle's centre first), and the check runs as for one of o."""
    from avmc.robot.scenario import sample_scenarios

    env_config = EnvConfig(configuration="E")
    d = ReachEnv(config=env_config).observation_space.shape[0]
    seen = []

    def reading(states):
        seen.append(states.copy())
        return cost(states[:, :d])

    report = check_certificate(_hand_tuned(ReachEnv(config=env_config)), reading, cost,
                               env_config, 0.1, rollout_episodes=1, workspace_states=5,
                               counterexamples=1, refine_rounds=1, seed=0, system_state=True)
    width = d + ReachEnv(config=env_config).system_state_size
    assert {s.shape for s in seen} == {(2, width)}
    env = ReachEnv(config=env_config)
    env.reset(options={"scenario": sample_scenarios(1, 0, "eval", env.distribution)[0]})
    np.testing.assert_allclose(seen[0][0, d:d + 3], env.scene.obstacles.center_m[0])
    assert np.isfinite(report.candidates["learned"].rollout_rate)


def test_a_critic_with_the_energy_term_is_handed_the_stored_energy():
    """With energy, each state ends in V_eps(x; pi(o)), the strict stored energy at the gains
    the policy asks there; the critic's error against the cost-to-go is of L without it."""
    from avmc.rl.lyapunov import asked_energy_j
    from avmc.robot.scenario import sample_scenarios

    env_config = EnvConfig(configuration="E")
    d = ReachEnv(config=env_config).observation_space.shape[0]
    seen = []

    def reading(states):  # L = 20 V: nothing of it is regressed on the cost-to-go
        seen.append(states.copy())
        return 20.0 * states[:, -1]

    policy = _hand_tuned(ReachEnv(config=env_config))
    report = check_certificate(policy, reading, cost, env_config, 0.1, rollout_episodes=1,
                               workspace_states=5, counterexamples=1, refine_rounds=1, seed=0,
                               system_state=True, energy=True)
    width = d + ReachEnv(config=env_config).system_state_size + 1
    assert {s.shape[1] for s in seen} == {width}
    env = ReachEnv(config=env_config)
    obs = env.reset(options={"scenario": sample_scenarios(1, 0, "eval", env.distribution)[0]})[0]
    assert seen[0][0, -1] == pytest.approx(asked_energy_j(env, policy(obs)), rel=1e-12)
    assert seen[0][0, -1] > 0.1  # the springs stretched at the start
    # the critic's error against the cost-to-go is of L less mu V: here 0 - cost-to-go
    rows = [row for row in report.candidates["learned"].breakdown.values()
            if "critic_minus_cost_to_go_median" in row]
    assert rows
    for row in rows:
        assert row["critic_minus_cost_to_go_median"] == pytest.approx(-row["cost_to_go_median"])
