"""The learned critic's certificate (issue 48): the ultimate-boundedness ball, the cost-to-go cut
where a target jumps, the certificate fit at the end of training, where eq. 7 fails, the tables
REPORT.md and ``avmc certify`` share."""

from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from avmc.envs.observation import ObservationLayout
from avmc.rl.certificate import KINDS, Region, certificate_tables
from avmc.rl.lyapunov import (
    LyapunovSettings,
    current_settings,
    known_cost,
    lambda_returns,
    outside_ball,
    task_cost,
)

LAYOUT = ObservationLayout(3)
EE = LAYOUT.end_effector


def _observation(error_m: float, speed_m_s: float) -> np.ndarray:
    obs = np.zeros(LAYOUT.core_size)
    obs[LAYOUT.error(EE)] = [error_m, 0.0, 0.0]
    obs[LAYOUT.velocity(EE)] = [0.0, speed_m_s, 0.0]
    return obs


@pytest.mark.parametrize("error_m, speed_m_s, outside", [
    (0.0, 0.0, False), (0.029, 0.0, False), (0.031, 0.0, True),  # at rest: the radius
    (0.0, 0.09, False), (0.0, 0.11, True),  # at the target: r s_v / s_e = 0.1 m/s
    (0.02, 0.08, True),  # an ellipsoid, not a box: (2/3)^2 + (0.8)^2 > 1
])
def test_the_ball_is_where_the_cost_is_below_its_radius(error_m, speed_m_s, outside):
    settings = LyapunovSettings(ball_radius_m=0.03)
    obs = _observation(error_m, speed_m_s)
    assert bool(outside_ball(obs[None], 3, settings)[0]) is outside
    # the certificate's region has the same ball
    assert Region.of(settings).in_ball(error_m, speed_m_s) is not outside


def test_ball_and_region_agree_on_random_states():
    rng = np.random.default_rng(0)
    for radius in (0.0, 0.02, 0.05):
        settings = LyapunovSettings(ball_radius_m=radius)
        region = Region.of(settings)
        for error, speed in rng.uniform(0, 0.2, (200, 2)):
            obs = _observation(error, speed)[None]
            assert bool(outside_ball(obs, 3, settings)[0]) is not region.in_ball(error, speed)


def test_a_candidate_with_the_energy_term_is_asked_where_the_path_is_blocked():
    """Region.of(settings, energy=True): only a moving obstacle touching the arm blocks; the
    task-error region of before (path_blocks) leaves out any contact and a blocked path."""
    from avmc.envs.reach import ReachEnv

    env = ReachEnv(configuration="4-6-E")
    settings = LyapunovSettings()
    old, new = Region.of(settings), Region.of(settings, energy=True)
    assert old.path_blocks and not new.path_blocks
    layout = env.layout
    for seed in range(20):  # a start whose target is far enough for a sphere between
        obs = env.reset(seed=seed)[0]
        hand = obs[layout.position(layout.end_effector)].astype(float)
        if np.linalg.norm(env.scene.target_m - hand) > 0.4:
            break
    obstacles = env.scene.obstacles
    radius = float(obstacles.radius_m[0])
    # the sphere halfway along the straight path: the path is blocked, the arm untouched
    obstacles.center_m[0] = 0.5 * (hand + env.scene.target_m)
    assert old.classify(env, obs) == "blocked" and new.classify(env, obs) == "inside"
    obstacles.center_m[0] = hand + [0.0, 0.0, radius]  # touching the hand, at rest
    assert old.classify(env, obs) == "blocked" and new.classify(env, obs) == "inside"
    obstacles.velocity_m_s[0] = [0.1, 0.0, 0.0]  # the same contact, the sphere moving
    assert new.classify(env, obs) == "blocked"


def test_the_ball_radius_is_bounded_by_the_issue():
    with pytest.raises(ValueError, match="less than or equal to 0.05"):
        LyapunovSettings(ball_radius_m=0.06)


def test_settings_of_an_older_model_file_take_the_new_defaults():
    old = LyapunovSettings(descent_rate=0.2)
    for name in ("ball_radius_m", "certificate_episodes", "descent_margin"):
        del old.__dict__[name]  # what an unpickled older file holds
    settings = current_settings(old)
    assert settings.descent_rate == 0.2
    assert settings.ball_radius_m == LyapunovSettings().ball_radius_m
    assert settings.certificate_episodes == LyapunovSettings().certificate_episodes


def test_the_known_term_is_the_cost_beyond_the_ball_and_continuous():
    settings = LyapunovSettings(ball_radius_m=0.03)
    errors = np.linspace(0.0, 0.2, 401)
    obs = np.stack([_observation(e, 0.0) for e in errors])
    c_b = known_cost(obs, 3, settings)
    inside = ~outside_ball(obs, 3, settings)
    assert np.all(c_b[inside] == 0.0) and np.all(c_b[~inside] > 0.0)
    threshold = (0.03 / 0.3) ** 2
    np.testing.assert_allclose(c_b[~inside], task_cost(obs, 3, settings)[~inside] - threshold)
    first = np.flatnonzero(~inside)[0]  # 0.5 mm beyond the surface: no jump to c's 0.01
    assert 0.0 < c_b[first] < 0.05 * threshold
    moving = _observation(0.1, 0.5)[None]  # the speed counts as the cost does
    assert known_cost(moving, 3, settings)[0] == pytest.approx(
        (0.1 / 0.3) ** 2 + 0.5 ** 2 - threshold)


def test_the_known_terms_lipschitz_bound_holds_on_the_box():
    """kappa c_B in normalised coordinates: no two states of the box further apart in L than
    the bound times their distance."""
    from avmc.rl.certificate import known_term_lipschitz

    settings, rng = LyapunovSettings(), np.random.default_rng(1)
    d = LAYOUT.core_size
    mean, std = rng.normal(0, 0.2, d), rng.uniform(0.05, 0.5, d)
    bound = known_term_lipschitz(50.0, mean, std, 3, settings)
    z = rng.uniform(-2.0, 2.0, (2000, d))
    values = 50.0 * known_cost(mean + std * z, 3, settings)
    i, j = rng.integers(0, len(z), (2, 5000))
    i, j = i[i != j], j[i != j]
    ratio = np.abs(values[i] - values[j]) / np.linalg.norm(z[i] - z[j], axis=1)
    assert 0.2 * bound < ratio.max() <= bound


def test_the_cost_to_go_is_cut_where_the_task_restarts():
    """lambda_returns with lambda = 1 and no critic is the realised sum: cut at a start."""
    costs = np.ones((6, 1))
    starts = np.array([[0], [0], [0], [1], [0], [0]], dtype=float)  # a new task at step 3
    targets = lambda_returns(costs, np.zeros((6, 1)), np.zeros(1), starts, np.zeros(1),
                             1.0, 1.0)
    assert targets[:, 0].tolist() == [3, 2, 1, 3, 2, 1]


@pytest.fixture(scope="module")
def short_model(tmp_path_factory):
    from avmc.envs.families import family_settings
    from avmc.rl.config import build_config
    from avmc.rl.train import build_model, make_vec_env

    config = build_config({
        "algo": "lyapunov-ppo", "total_steps": 2048, "n_envs": 4, "rollout_steps": 1024,
        "batch_size": 256, "n_epochs": 1, "eval_every": 10**9, "seed": 0,
        "env": {"configuration": "E", **family_settings("dynamic")},
        "lyapunov": {"certificate_episodes": 0}})
    folder = tmp_path_factory.mktemp("short")
    model = build_model(config, make_vec_env(config, 0), Path(folder))
    model.tensorboard_log = None
    model.learn(2048)
    return model


def _states(model, n=8):
    """Raw states [o, s] of reset episodes of the model's falsifier env."""
    env, _ = model._falsifier()
    return np.stack([np.concatenate([env.reset(seed=s)[0], env.system_state()])
                     for s in range(n)])


def test_the_candidate_is_the_network_plus_the_known_term(short_model):
    """L = L_psi(o, s) + kappa c_B(o): a certificate widened from the training critic is that
    critic's function plus the known term, whatever s, until its s-weights move."""
    import copy

    from avmc.rl.lyapunov import CertificateNetwork

    model = copy.deepcopy(short_model)
    assert model.known_weight == 0.0 and model.certificate is None  # trained, not fitted
    states = _states(model)
    d = model._obs_dim
    raw = states[:, :d]
    network = model.lyapunov_values(model.policy_observations(raw))
    np.testing.assert_allclose(model.certificate_values(states), network)  # no certificate
    # a file of avmc before the certificate network: its critic fitted in place, kappa saved
    model.known_weight = 50.0
    np.testing.assert_allclose(model.certificate_values(states) - network,
                               50.0 * known_cost(raw, model.n_nodes, model.lyapunov),
                               rtol=1e-5, atol=1e-4)
    model.known_weight = 0.0
    model.certificate = CertificateNetwork.widened(model.lyapunov_critic, states, d)
    kappa = model.known_weight = model.lyapunov.known_cost_weight
    assert model.reads_system_state
    full = model.certificate_values(states)
    np.testing.assert_allclose(full - network, kappa * known_cost(raw, model.n_nodes,
                                                                    model.lyapunov),
                               rtol=1e-5, atol=1e-4)
    assert np.all(full - network > 0)  # reset states are far from their targets
    other = states.copy()
    other[:, d:] += 1.0  # another system state: zero weights do not read it
    np.testing.assert_allclose(model.certificate_values(other), full, rtol=1e-6)
    weights = dict(model.certificate.weights)
    weights["net.0.weight"] = weights["net.0.weight"] + 0.1
    model.certificate = CertificateNetwork(weights, model.certificate.system_mean,
                                           model.certificate.system_std)
    model._certificate_module = None
    assert not np.allclose(model.certificate_values(other), model.certificate_values(states))
    with pytest.raises(ValueError, match="reads states of"):
        model.certificate_values(raw)  # o without s: refused, not misread


def test_the_fitted_candidate_is_saved_with_the_model(short_model, tmp_path):
    """A model file holds the certificate's network, standardisation and kappa (older files:
    none, kappa 0)."""
    import copy

    from avmc.rl.lyapunov import CertificateNetwork, LyapunovPPO

    model = copy.deepcopy(short_model)
    states = _states(model)
    model.certificate = CertificateNetwork.widened(model.lyapunov_critic, states,
                                                   model._obs_dim)
    model.known_weight = 50.0
    model.save(tmp_path / "model.zip")
    loaded = LyapunovPPO.load(tmp_path / "model.zip")
    assert loaded.known_weight == 50.0 and loaded.reads_system_state
    np.testing.assert_array_equal(loaded.certificate.system_std, model.certificate.system_std)
    loaded._vec_normalize_env = model.get_vec_normalize_env()
    np.testing.assert_allclose(loaded.certificate_values(states),
                               model.certificate_values(states), rtol=1e-6)


def test_the_candidate_adds_the_stored_energy_of_its_last_column(short_model, tmp_path):
    """With mu > 0 the certified candidate is L_psi(x) + kappa c_B(o) + mu V, V the last
    column of its states (the stored energy at the policy's gains); a state without it is
    refused, and mu is saved with the model."""
    import copy

    from avmc.rl.lyapunov import CertificateNetwork, LyapunovPPO

    model = copy.deepcopy(short_model)
    states = _states(model)
    model.certificate = CertificateNetwork.widened(model.lyapunov_critic, states,
                                                   model._obs_dim)
    model.known_weight = 50.0
    regressed = model.certificate_values(states)
    model.energy_weight = 20.0
    assert model.reads_energy
    energy = np.linspace(0.5, 4.0, len(states))
    full = np.hstack([states, energy[:, None]])
    np.testing.assert_allclose(model.certificate_values(full) - regressed, 20.0 * energy,
                               rtol=1e-6)
    with pytest.raises(ValueError, match="stored energy"):
        model.certificate_values(states)  # [o, s] without V: refused, not misread
    model.save(tmp_path / "model.zip")
    loaded = LyapunovPPO.load(tmp_path / "model.zip")
    loaded._vec_normalize_env = model.get_vec_normalize_env()
    assert loaded.energy_weight == 20.0
    np.testing.assert_allclose(loaded.certificate_values(full), model.certificate_values(full),
                               rtol=1e-6)


def test_the_fits_states_end_in_the_energy_at_the_policys_gains(short_model):
    """The fit's rollouts and one-step states carry V_eps(x; pi(o)): the strict stored energy
    at the gains of the deterministic action there (asked_energy_j)."""
    import copy

    from avmc.envs.reach import CROSS_TIME_S
    from avmc.rl.lyapunov import asked_energy_j
    from avmc.robot.scenario import sample_scenarios

    model = copy.deepcopy(short_model)
    env, _ = model._falsifier()
    scenario = sample_scenarios(1, 0, "train", env.distribution)[0]
    rollouts = model._deterministic_rollouts([scenario], np.random.default_rng(0))
    first = env.reset(options={"scenario": scenario})[0]
    action = model._deterministic_action()(first)
    assert rollouts.now[0, -1] == pytest.approx(asked_energy_j(env, action), rel=1e-12)
    assert asked_energy_j(env, action) == env.stored_energy_j(
        env.gain_box.to_gains(action), cross_time_s=CROSS_TIME_S)
    now, after = model._one_step_pairs(8, np.random.default_rng(1))
    assert now.shape == after.shape == (8, rollouts.now.shape[1])
    assert np.isfinite(now[:, -1]).all() and (now[:, -1] > 0).all()
    model.lyapunov = model.lyapunov.model_copy(update={"energy_weight_per_j": 0.0})
    now, _ = model._one_step_pairs(8, np.random.default_rng(1))
    assert now.shape[1] == rollouts.now.shape[1] - 1  # mu = 0: no energy column


@pytest.mark.slow(weight=6)
def test_rollouts_bootstrap_the_cost_to_go_where_a_task_is_cut(short_model):
    """In the dynamic family the target jumps: the realised cost-to-go stops there and goes
    on from the old task's o' (the env's observation_before_jump), as at the time limit; the
    step across the jump is a transition of the old task."""
    from avmc.robot.scenario import sample_scenarios

    model = short_model
    env, _ = model._falsifier()
    settings, jumps, d = model.lyapunov, 0, model._obs_dim
    layout = env.layout
    for scenario in sample_scenarios(3, 0, "train", env.distribution):  # one episode each
        rollouts = model._deterministic_rollouts([scenario], np.random.default_rng(0))
        now, after, to_go = rollouts.now, rollouts.after, rollouts.to_go
        # [o, s, V]: V the stored energy at the policy's gains (the candidate's mu V term)
        assert rollouts.energy_column and now.shape[1] == d + env.system_state_size + 1
        assert np.isfinite(now).all() and np.isfinite(after[:, :-1]).all()
        # the step at the jump: the next o has the new target, its o' the old one
        across = np.append(~np.isclose(now[1:, layout.target],
                                       now[:-1, layout.target]).all(axis=1), False)
        # the old task's o' at a jump has no energy of its springs: unknown, so not hinged
        np.testing.assert_array_equal(np.isnan(after[:, -1]), across)
        np.testing.assert_array_equal(after[~across, -1][:-1], now[1:, -1][~across[:-1]])
        np.testing.assert_allclose(after[:, layout.target], now[:, layout.target])
        jumps += across.sum()
        cost = (task_cost(now, model.n_nodes, settings)
                * outside_ball(now, model.n_nodes, settings))
        for t in np.flatnonzero(across):
            assert to_go[t] == pytest.approx(cost[t])  # nothing after the jump is charged
            np.testing.assert_array_equal(rollouts.tail[t - 5:t + 1],
                                          np.tile(after[t], (6, 1)))  # the task's tail
            assert rollouts.tail_discount[t] == 1.0  # one step to its tail (gamma 1)
        # within a task, L's target falls by the step's cost (0 inside the ball)
        within = np.flatnonzero(~across[:-1])
        np.testing.assert_allclose(to_go[within] - to_go[within + 1], cost[within],
                                   rtol=1e-9, atol=1e-9)
        assert to_go[-1] == pytest.approx(cost[-1])  # the time limit cuts it too,
        np.testing.assert_array_equal(rollouts.tail[-1], after[-1])  # and it goes on there
        boot = rollouts.targets(lambda x: np.full(len(x), 2.0))
        np.testing.assert_allclose(boot, to_go + 2.0)
    assert jumps > 0  # the family's targets jump within the episode


@pytest.mark.slow(weight=10)
def test_the_certificate_fit_lowers_the_violations_on_fresh_states(short_model):
    """The fit at the end of learn(): on fresh workspace states (another generator than the
    fit's) eq. 7 fails less often outside the ball than before it."""
    import copy

    model = copy.deepcopy(short_model)
    fresh = np.random.default_rng(123)
    before = model._falsify_certificate(400, fresh)[2]  # none fitted: the training critic
    model.lyapunov = model.lyapunov.model_copy(update={
        "certificate_episodes": 4, "certificate_states": 1024, "certificate_epochs": 100,
        "certificate_share": 1.0, "certificate_starts": 2, "certificate_validation_episodes": 2})
    stats = model.fit_certificate()
    after = model._falsify_certificate(400, np.random.default_rng(123))[2]
    rates = [stats[f"certificate/start_{k}_validation_rate"] for k in range(2)]
    assert sum(key.startswith("certificate/start_0_falsifier") for key in stats) == 2
    # the start kept is the one that held eq. 7 on the most validation transitions
    assert model.certificate.validation_rate == max(rates)
    assert rates[stats["certificate/kept_start"]] == max(rates)
    assert model.known_weight == model.lyapunov.known_cost_weight  # the fitted candidate's
    assert model.energy_weight == model.lyapunov.energy_weight_per_j and model.reads_energy
    assert model.reads_system_state
    assert after < 0.75 * before, (before, after)  # measured: 1.0 -> 0.54


def _record(rollout_rate=0.9, radius=0.03, ends=(0.01, 0.02), breakdown=None):
    from avmc.rl.certificate import CandidateReport, CertificateReport

    learned = CandidateReport("learned", "eq. 7", rollout_rate, 0.97, 0.5, 0.6, float("nan"),
                              0.01, 0.1, breakdown=breakdown or {})
    strict = CandidateReport("strict", "V_eps", 1.0, 1.0, 1.0, 1.0, 0.95, 0.0, 0.0)
    return asdict(CertificateReport(
        {"learned": learned, "strict": strict}, asdict(Region(radius, radius / 0.3)), 100, 50,
        0.3, 0.6, {"goal": 0.5, "blocked": 0.2}, {"goal": 0.1, "blocked": 0.3}, "none",
        list(ends)))


def test_the_certificate_tables_name_the_ball_the_region_and_the_endings():
    breakdown = {k: {"rollout_share": share, "rollout_rate": rate}
                 for k, share, rate in zip(KINDS, (0.2, 0.7, 0.1), (1.0, 0.8, float("nan")),
                                           strict=True)}
    lines = certificate_tables([("seed-0", _record(breakdown=breakdown)),
                                ("seed-1", _record(0.95, ends=(0.01, 0.04)))])
    text = "\n".join(lines)
    seed0 = next(line for line in lines if line.startswith("| seed-0 | 0.900"))
    # the region: 0.3 of all steps is 0.6 of the 0.5 outside the ball
    assert "| 0.60 | 0.50, 0.20 | 0.030 | 0.015 / 0.020, 100% |" in seed0
    assert "0.040, 50%" in text  # seed 1: one of its two episodes ends outside the ball
    assert "| seed-0 | 0.20, 1.000 | 0.70, 0.800 | 0.10, – |" in text
    assert "| seed-1 | strict | 1.000 | 1.000 | 0.950 |" in text


def test_the_lipschitz_reach_of_a_known_network():
    from avmc.rl.certificate import lipschitz_reach

    weights = [np.diag([2.0, 1.0]), np.array([[3.0, 0.0]])]  # spectral norms 2 and 3
    reach = lipschitz_reach(weights, margin=0.6)
    assert reach["bound"] == pytest.approx(6.0)
    assert reach["radius"] == pytest.approx(0.05)  # 0.6 / (2 * 6)
    assert reach["log10_cells"] == pytest.approx(2 * np.log10(2.0 / 0.05))
    assert np.isnan(lipschitz_reach(weights, margin=float("nan"))["radius"])


@pytest.mark.slow(weight=4)
def test_only_the_last_refinement_stage_fits_the_certificate(tmp_path):
    """Earlier stages' critics are not certified: no fit there (each stage's config.json says
    so, and its warm-started model follows its own config); the last stage fits it."""
    import json

    from avmc.cli import main
    from avmc.rl.lyapunov import LyapunovPPO

    overrides = tmp_path / "tiny.toml"
    overrides.write_text('n_envs = 4\nrollout_steps = 512\nbatch_size = 256\n'
                         'eval_episodes = 1\n[env]\nepisode_steps = 200\n'
                         '[lyapunov]\ncertificate_episodes = 4\ncertificate_share = 1.0\n')
    out = tmp_path / "refine"
    assert main(["refine", "--start-trials", "2", "--start-episodes", "1", "--stages", "2",
                 "--steps", "4096", "--eval-episodes", "1", "--algo", "lyapunov-ppo",
                 "--config-file", str(overrides), "--task", "reach gently",
                 "--out", str(out)]) == 0
    episodes, fitted = [], []
    for stage in (1, 2):
        config = json.loads((out / f"stage-{stage}" / "config.json").read_text())
        episodes.append(config["lyapunov"]["certificate_episodes"])
        model = LyapunovPPO.load(out / f"stage-{stage}" / "model.zip")
        fitted.append((model.lyapunov.certificate_episodes, model.known_weight))
    assert episodes == [0, 4]
    assert fitted == [(0, 0.0), (4, model.lyapunov.known_cost_weight)]


def test_the_tables_say_what_the_certified_candidate_reads():
    record = _record()
    record["critic"] = {"inputs": "o, the system state and the stored energy",
                        "system_state_size": 96, "known_weight": 50.0,
                        "energy_weight_per_j": 20.0, "validation_rate": 0.93}
    older = {**record, "critic": {"inputs": "o and the system state", "system_state_size": 96,
                                  "known_weight": 50.0, "validation_rate": 0.9}}
    text = "\n".join(certificate_tables([("seed-0", record), ("older", older)]))
    assert ("seed-0: reads o, the system state and the stored energy (96 numbers of system "
            "state), kappa 50, mu 20 per J, eq. 7 on 0.930 of its validation transitions"
            ) in text
    assert "older: reads o and the system state (96 numbers of system state), kappa 50, mu 0" \
        in text  # a record from before the energy term


def test_the_fit_can_draw_its_one_step_states_near_the_rollouts(short_model):
    """certificate_near_share: the fit's one-step states from perturbed snapshots of its
    rollouts' steps outside the ball, each a few cm from where the loop was."""
    import copy

    from avmc.robot.scenario import sample_scenarios

    model = copy.deepcopy(short_model)
    model.lyapunov = model.lyapunov.model_copy(update={"certificate_near_share": 1.0})
    env, _ = model._falsifier()
    rng = np.random.default_rng(0)
    rollouts = model._deterministic_rollouts(sample_scenarios(1, 0, "train", env.distribution),
                                             rng)
    d = model._obs_dim
    outside = outside_ball(rollouts.now[:, :d], model.n_nodes, model.lyapunov)
    assert len(rollouts.snapshots) == outside.sum() > 0
    now, after = model._one_step_pairs(16, rng, rollouts)
    assert now.shape == after.shape == (16, rollouts.now.shape[1])
    layout = env.layout
    hand = layout.position(layout.end_effector)

    def gap(states):  # each state's hand to the nearest rollout state's outside the ball
        return np.linalg.norm(states[:, None, hand] - rollouts.now[None, outside][..., hand],
                              axis=2).min(axis=1)

    model.lyapunov = model.lyapunov.model_copy(update={"certificate_near_share": 0.0})
    far, _ = model._one_step_pairs(16, rng, rollouts)  # across the workspace again
    assert far.shape == now.shape
    # 0.02 rad per joint moves the hand a couple of cm; the workspace's +-0.5 rad, tens
    assert np.median(gap(now)) < 0.03 < np.median(gap(far))
