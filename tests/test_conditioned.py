"""The conditioned policy: the Guidance in the observation, its training distribution, the
start distilled from a pool of shaped optima, resume, and the commands that serve a text."""

import json

import numpy as np
import pytest

from avmc.cli import main
from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.evaluation.fixed_gains import constant_policy
from avmc.evaluation.records import read_csv_rows
from avmc.llm.advisors import OfflineAdvisor
from avmc.llm.conditioning import (
    GUIDANCE_FEATURES,
    ConditionedReward,
    GuidanceDistribution,
    eq9_guidance,
    guidance_features,
    neutral_guidance,
    priority_guidance,
)
from avmc.llm.shaping import ShapedReward, gain_limits
from avmc.robot.scenario import sample_scenarios

TINY_ENV = {"configuration": "E", "episode_steps": 100}
TINY = {"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 2, "env": TINY_ENV,
        "eval_every": 10**9, "eval_episodes": 1, "checkpoint_every": 1024,
        "conditioning": {"start_trials": 2, "start_episodes": 2, "start_guidances": 16,
                         "start_fit_steps": 20}}


def test_features_lie_in_the_box_and_move_with_what_they_name():
    rng = np.random.default_rng(0)
    distribution = GuidanceDistribution()
    features = np.stack([guidance_features(distribution.sample(rng)) for _ in range(300)])
    assert features.shape == (300, len(GUIDANCE_FEATURES))
    assert features.min() >= -1.0 and features.max() <= 1.0
    assert np.all(features.std(axis=0)[[0, 1, 2, 3, 5, 6]] > 0.05)  # v* is not drawn
    assert np.all(guidance_features(eq9_guidance())[:3] == -1.0)  # every lambda 0
    safe = priority_guidance({"safety": 1.0})
    fast = priority_guidance({"efficiency": 1.0})
    index = GUIDANCE_FEATURES.index
    assert guidance_features(safe)[index("lambda_unsafe")] > \
        guidance_features(fast)[index("lambda_unsafe")]
    assert guidance_features(safe)[index("force_n")] < guidance_features(fast)[index("force_n")]
    assert guidance_features(fast)[index("time_s")] < guidance_features(safe)[index("time_s")]


def test_a_drawn_guidance_is_the_offline_advisors_for_the_same_priorities():
    """One map from a reading to a Guidance: --priority through the advisor and the sampler's
    priority_guidance give the same weights and thresholds."""
    priority = {"safety": 0.6, "compliance": 0.1, "efficiency": 0.3}
    advisor = OfflineAdvisor(gain_limits(EnvConfig(configuration="E").gain_box()), priority)
    read = advisor.advise("Reach the target within 0.4 s.", None, 1).parsed()
    drawn = priority_guidance(priority, {"time_s": 0.4})
    assert read.weights == pytest.approx(drawn.weights)
    assert read.thresholds == drawn.thresholds
    assert read.labels == drawn.labels


def test_the_distribution_draws_eq9_and_stated_limits_in_its_shares():
    rng = np.random.default_rng(1)
    drawn = [GuidanceDistribution(eq9_share=0.2, stated_share=0.5).sample(rng)
             for _ in range(2000)]
    eq9 = np.mean([not any(g.labels.values()) for g in drawn])
    assert 0.16 < eq9 < 0.24
    shaped = [g for g in drawn if any(g.labels.values())]
    forces = np.array([g.thresholds.force_n for g in shaped])
    # a stated force limit lies in [2, 40] N; the priorities' F* is 20 N / (3 p)
    assert np.mean((forces >= 2.0) & (forces <= 40.0)) > 0.5
    with pytest.raises(ValueError, match="force_n"):
        GuidanceDistribution(force_limit_n=(0.1, 5.0))


def test_the_wrapper_shapes_as_shaped_reward_and_appends_the_guidance():
    config = EnvConfig(**TINY_ENV)
    guidance = priority_guidance({"safety": 1.0, "efficiency": 0.5}, {"force_n": 3.0})
    conditioned = ConditionedReward(ReachEnv(config=config), GuidanceDistribution())
    shaped = ShapedReward(ReachEnv(config=config), guidance)
    scenario = sample_scenarios(1, 3, "train", conditioned.unwrapped.distribution)[0]
    a, _ = conditioned.reset(options={"scenario": scenario, "guidance": guidance})
    b, _ = shaped.reset(options={"scenario": scenario})
    assert conditioned.observation_space.contains(a)
    np.testing.assert_array_equal(a[: len(b)], b)
    np.testing.assert_array_equal(a[len(b):], guidance_features(guidance))
    action = np.zeros(conditioned.action_space.shape)
    for _ in range(50):
        a, ra, *_ = conditioned.step(action)
        b, rb, *_ = shaped.step(action)
        assert ra == rb
        np.testing.assert_array_equal(a[len(b):], guidance_features(guidance))


def test_a_guidance_given_at_reset_brings_its_gain_priors():
    from avmc.llm.guidance import GainPriors

    env = ConditionedReward(ReachEnv(config=EnvConfig(**TINY_ENV)), GuidanceDistribution())
    narrow = priority_guidance({"safety": 1.0}).model_copy(
        update={"gain_priors": GainPriors(stiffness_n_per_m=(50.0, 60.0))})
    env.reset(seed=0, options={"guidance": narrow})
    env.step(np.ones(env.action_space.shape))  # the box's stiffest
    assert env.unwrapped.last_gains.stiffness_n_per_m[-1] == pytest.approx(60.0)


def test_the_wrapper_draws_a_new_guidance_each_episode_and_restores_its_stream():
    env = ConditionedReward(ReachEnv(config=EnvConfig(**TINY_ENV)), GuidanceDistribution())
    env.reset(seed=5)
    first = env.guidance
    state = env.state()
    drawn = [env.reset()[0][-len(GUIDANCE_FEATURES):] for _ in range(3)]
    assert not np.allclose(drawn[0], drawn[1])
    env.restore(state)
    assert env.guidance == first
    again = [env.reset()[0][-len(GUIDANCE_FEATURES):] for _ in range(3)]
    np.testing.assert_array_equal(drawn, again)


def test_the_pool_scores_a_guidance_as_the_search_objective_does():
    from avmc.experiments.conditioned import search_pool
    from avmc.experiments.tuning import mean_return

    config = EnvConfig(**TINY_ENV)
    pool, record = search_pool(config, trials=3, episodes=2, seed=1)
    assert record["candidates"] == len(pool.actions) >= 3
    reach = ReachEnv(config=config)
    guidance = priority_guidance({"safety": 1.0}, {"force_n": 2.0})
    returns = pool.shaped_returns(guidance)
    # the search's scenarios are the first anchor's (seed 1)
    scenarios = sample_scenarios(2, 1, "train", reach.distribution)
    # the distillation's target: the soft-max of the candidates, the best one as it sharpens
    np.testing.assert_allclose(pool.target(guidance, temperature=1e-6), pool.best(guidance))
    soft = pool.target(guidance, temperature=100.0)
    assert np.all(soft >= pool.actions.min(axis=0)) and np.all(soft <= pool.actions.max(axis=0))
    for k in (0, int(np.argmax(returns))):
        assert returns[k] == pytest.approx(
            mean_return(reach, constant_policy(pool.actions[k]), scenarios, guidance), rel=1e-5)


def _train(tmp_path, out, steps: int, **changes) -> int:
    import yaml

    config = tmp_path / f"c{len(list(tmp_path.glob('c*.yaml')))}.yaml"
    config.write_text(yaml.safe_dump({**TINY, **changes}))
    return main(["train", "--conditioned", "--config-file", str(config), "--steps", str(steps),
                 "--out", str(out)])


@pytest.mark.slow(weight=20)
def test_a_conditioned_run_starts_at_the_distilled_optima_and_extends_exactly(tmp_path):
    """The start is written beside the run; the policy's action depends on the Guidance from
    step 0; a run extended from its checkpoint draws the same Guidances as one trained
    straight (the wrapper's stream goes through the checkpoint)."""
    from avmc.rl.run import TrainedRun

    straight, extended = tmp_path / "straight", tmp_path / "extended"
    assert _train(tmp_path, straight, 2048) == 0
    assert _train(tmp_path, extended, 1024) == 0
    assert _train(tmp_path, extended, 2048) == 0
    a = read_csv_rows(straight / "seed-0" / "curve.csv")
    b = read_csv_rows(extended / "seed-0" / "curve.csv")
    assert len(a) == len(b) >= 8
    np.testing.assert_allclose([float(r["return"]) for r in a],
                               [float(r["return"]) for r in b], rtol=1e-6)
    start = json.loads((straight / "seed-0" / "start.json").read_text())
    assert start["guidances"] == 16 + 11 and start["fit_steps"] == 20
    assert (straight / "start-pool.npz").exists()
    run = TrainedRun.open(straight / "seed-0")
    assert run.conditioned
    obs = ReachEnv(config=run.env).reset(seed=0)[0]
    safe = run.policy(guidance=priority_guidance({"safety": 1.0}))(obs)
    fast = run.policy(guidance=priority_guidance({"efficiency": 1.0}))(obs)
    assert np.abs(safe - fast).max() > 1e-3
    # served from policy.npz without torch, as from the SB3 model
    assert run.arrays_path is not None
    model, vec_normalize = run.load_model()
    guidance = priority_guidance({"compliance": 1.0}, {"force_n": 4.0})
    for seed in range(3):
        obs = ReachEnv(config=run.env).reset(seed=seed)[0]
        np.testing.assert_allclose(run.policy(guidance=guidance)(obs),  # float32 rounding
                                   run.policy(model, vec_normalize, guidance=guidance)(obs),
                                   rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match="conditioned policy"):
        run.policy()
    begun = TrainedRun.open(straight / "seed-0" / "start" / "model.zip")
    assert begun.conditioned and begun.normalisation_path.parent.name == "start"


@pytest.mark.slow(weight=15)
def test_eval_holds_a_conditioned_policy_at_a_text_or_a_guidance_file(tmp_path, capsys):
    """The default run is the distilled start (0 PPO steps): its model is the start's."""
    from avmc.rl.run import TrainedRun

    run = tmp_path / "run"
    assert _train(tmp_path, run, 0) == 0
    status = json.loads((run / "seed-0" / "status.json").read_text())
    assert status == {**status, "state": "finished", "num_timesteps": 0}
    obs = ReachEnv(config=EnvConfig(**TINY_ENV)).reset(seed=0)[0]
    guidance = priority_guidance({"efficiency": 1.0})
    np.testing.assert_array_equal(
        TrainedRun.open(run / "seed-0").policy(guidance=guidance)(obs),
        TrainedRun.open(run / "seed-0" / "start" / "model.zip").policy(guidance=guidance)(obs))
    capsys.readouterr()
    out = tmp_path / "eval"
    assert main(["eval", "--controller", str(run), "--task",
                 "Never press on the glass with more than 5 N.", "--episodes", "2",
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    served = metrics["controllers"][0]["guidance"]
    assert served["thresholds"]["force_n"] == 5.0
    assert "serves priorities" in capsys.readouterr().err
    guidance = tmp_path / "g.json"
    guidance.write_text(neutral_guidance().model_dump_json())
    capsys.readouterr()
    assert main(["eval", "--controller", str(run), "--guidance", str(guidance),
                 "--episodes", "1", "--out", str(tmp_path / "eval2")]) == 0
    # without a task, with both, a fixed-gain controller with one, a broken file: one line
    for argv in (["--controller", str(run)],
                 ["--controller", str(run), "--task", "x", "--guidance", str(guidance)],
                 ["--controller", "best-fixed", "--task", "Be quick."]):
        capsys.readouterr()
        assert main(["eval", *argv, "--episodes", "1", "--out", str(tmp_path / "e3")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
    for kind in ("actions", "curves"):  # a run of 0 steps has nothing to plot: one line
        capsys.readouterr()
        assert main(["plot", kind, str(run), "--out", str(tmp_path / "p.png")]) == 2
        assert "trained no PPO step" in capsys.readouterr().err
    frame = tmp_path / "frame.png"
    assert main(["render", "--controller", str(run / "seed-0"), "--task", "Hurry up.",
                 "--out", str(frame)]) == 0
    assert frame.stat().st_size > 1000
    guidance.write_text('{"labels": {}}')
    assert main(["eval", "--controller", str(run), "--guidance", str(guidance),
                 "--episodes", "1", "--out", str(tmp_path / "e4")]) == 2
    assert "is not a Guidance" in capsys.readouterr().err


@pytest.mark.slow(weight=10)
def test_lyapunov_ppo_trains_a_conditioned_policy_on_4_6_e(tmp_path):
    """The falsifier's states read a drawn Guidance too (its observations are the policy's)."""
    from avmc.rl.run import TrainedRun

    run = tmp_path / "lyap"
    assert _train(tmp_path, run, 1024, algo="lyapunov-ppo", eval_every=512,
                  env={"configuration": "4-6-E", "episode_steps": 100}) == 0
    rows = read_csv_rows(run / "seed-0" / "evaluations.csv")
    assert rows and all(0.0 <= float(r["decrease_rate"]) <= 1.0 for r in rows)
    policy = TrainedRun.open(run / "seed-0").policy(guidance=neutral_guidance())
    obs = ReachEnv(config=EnvConfig(configuration="4-6-E", episode_steps=100)).reset(seed=0)[0]
    assert policy(obs).shape == (8,)


def test_a_budget_of_zero_and_the_pool_options_are_a_conditioned_runs(tmp_path, capsys):
    for argv in (["--steps", "0"], ["--pool-trials", "2"]):
        assert main(["train", *argv, "--out", str(tmp_path / "r")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "conditioned" in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow(weight=15)
def test_refine_starts_at_a_conditioned_policy_held_at_each_stages_guidance(tmp_path, capsys):
    """``refine --start RUN``: Stage 1 is the conditioned policy (warm-started, no search),
    each stage reads its own Guidance; the refined stage serves its text without --task; a
    run that is not conditioned, or an option that changes the run's settings, is refused."""
    from avmc.rl.run import TrainedRun

    run = tmp_path / "run"
    assert _train(tmp_path, run, 0) == 0
    text = "Never press on the glass with more than 5 N."
    out = tmp_path / "refined"
    capsys.readouterr()
    assert main(["refine", "--start", str(run), "--task", text, "--steps", "1536",
                 "--eval-episodes", "1", "--out", str(out)]) == 0
    assert not (out / "start.json").exists()  # no shaped-optimum search
    refined = json.loads((out / "refine.json").read_text())
    assert refined["start"] == {"mode": "conditioned", "policy": str(run / "seed-0")}
    stage = TrainedRun.open(out / "stage-1")
    assert stage.conditioned and stage.serves_one_guidance
    assert stage.guidance.thresholds.force_n == 5.0
    manifest = json.loads((out / "stage-1" / "manifest.json").read_text())
    assert manifest["warm_start"] == str(run / "seed-0")
    # the stage starts where the conditioned policy is at this Guidance, and it learnt from there
    obs = ReachEnv(config=stage.env).reset(seed=0)[0]
    start = TrainedRun.open(run / "seed-0").policy(guidance=stage.guidance)(obs)
    assert np.abs(stage.policy()(obs) - start).max() < 0.2
    assert main(["eval", "--controller", str(out / "stage-3"), "--episodes", "1",
                 "--out", str(tmp_path / "eval")]) == 0
    import yaml

    plain = tmp_path / "plain.yaml"
    plain.write_text(yaml.safe_dump({k: v for k, v in TINY.items() if k != "conditioning"}))
    assert main(["train", "--config-file", str(plain), "--steps", "512",
                 "--out", str(tmp_path / "plain")]) == 0
    for argv in (["--start", str(tmp_path / "nowhere")],
                 ["--start", str(tmp_path / "plain")],
                 ["--start", str(run), "--nodes", "4-6-E"],
                 ["--start", str(run), "--algo", "lyapunov-ppo"]):
        capsys.readouterr()
        assert main(["refine", *argv, "--task", text, "--out", str(tmp_path / "r2")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
    assert not (tmp_path / "r2").exists()
