"""The task text reaches the arm: shaped returns, the shaped optimum a refinement starts at,
label hysteresis, and (slow) two opposite texts refined into opposite behaviour."""

import json

import numpy as np
import pytest

from avmc.cli import main
from avmc.envs.reach import EnvConfig, ReachEnv
from avmc.evaluation.episode import run_episode
from avmc.evaluation.fixed_gains import constant_policy
from avmc.experiments.refine import StageStart, shaped_optimum
from avmc.llm.advisors import HOLD_FRACTION, OfflineAdvisor
from avmc.llm.feedback import Feedback
from avmc.llm.guidance import Guidance, Thresholds
from avmc.llm.shaping import ShapedReward, episode_penalty, gain_limits
from avmc.rl.config import TrainConfig
from avmc.robot.scenario import sample_scenarios

ALL = {"rigid": True, "unsafe": True, "inefficient": True}
SAFETY = Guidance(labels=ALL, weights={"rigid": 0.0, "unsafe": 0.5, "inefficient": 0.0},
                  thresholds=Thresholds(force_n=3.0, time_s=2.5))
SPEED = Guidance(labels=ALL, weights={"rigid": 0.0, "unsafe": 0.0, "inefficient": 0.5},
                 thresholds=Thresholds(force_n=200.0, time_s=0.15))


@pytest.mark.parametrize("configuration", ["E", "4-6-E"])
def test_episode_penalty_is_what_the_shaped_reward_subtracts(configuration):
    guidance = Guidance(labels=ALL, weights={"rigid": 0.1, "unsafe": 0.2, "inefficient": 0.3},
                        thresholds=Thresholds(stiffness_n_per_m=300.0, speed_m_s=0.1,
                                              force_n=5.0, time_s=0.2))
    env = ReachEnv(configuration=configuration)
    action = np.full(env.gain_box.action_dim, 0.6)
    for scenario in sample_scenarios(2, 3, "train", env.distribution):
        trace = run_episode(env, constant_policy(action), scenario)
        shaped = ShapedReward(ReachEnv(configuration=configuration), guidance)
        shaped.reset(options={"scenario": scenario})
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = shaped.step(action)
            total, done = total + reward, terminated or truncated
        penalty = episode_penalty(trace, guidance, env.config.n_nodes)
        assert penalty > 0  # the predicates do fire here, so the equality says something
        assert trace.reward.sum() - penalty == pytest.approx(total, abs=1e-3)


@pytest.mark.slow(weight=16)  # two CMA-ES searches, 5 s: keeps make test-fast under a minute
def test_a_safety_and_a_speed_guidance_start_stage_one_apart():
    """The shaped optimum moves from eq. 9's best-fixed the way each Guidance asks."""
    config = TrainConfig(env=EnvConfig(configuration="E"))
    start = StageStart(trials=12, episodes=16)
    soft = shaped_optimum(config, SAFETY, start)
    fast = shaped_optimum(config, SPEED, start)
    first = soft["history"][0], fast["history"][0]  # the first trial is best-fixed
    assert soft["train_mean_return"] > first[0] and fast["train_mean_return"] > first[1]
    assert soft["gains"]["Kp_E"] < 0.8 * fast["gains"]["Kp_E"]


def test_a_label_is_held_until_its_metric_is_well_inside_its_threshold():
    advisor = OfflineAdvisor(gain_limits(EnvConfig(configuration="E").gain_box()),
                             priority={"safety": 1.0, "compliance": 0.0, "efficiency": 0.0})
    first = advisor.advise("any", None, 1).parsed()
    f_star = first.thresholds.force_n
    calm = {"final_error_m": 0.01, "reach_time_s": 0.2, "success_rate": 1.0,
            "oscillation_count": 0.0, "overshoot_m": 0.0, "kp_e_mean_n_per_m": 100.0,
            "rate_rigid": 0.0, "rate_unsafe": 0.0, "rate_inefficient": 0.0}

    def unsafe_at(force_n: float, previous: Guidance) -> bool:
        feedback = Feedback(1, {}, {**calm, "peak_force_n": force_n}, previous=previous)
        return advisor.advise("any", feedback, 2).parsed().labels["unsafe"]

    assert unsafe_at(0.9 * f_star, first)  # just under F*: held
    assert not unsafe_at(0.9 * HOLD_FRACTION * f_star, first)  # well inside: dropped
    unlabelled = first.model_copy(update={"labels": {**first.labels, "unsafe": False}})
    assert not unsafe_at(0.9 * f_star, unlabelled)  # not on before: not turned on under F*


def test_every_task_still_asks_the_arm_to_arrive():
    """A safety-first reading keeps an inefficient label that fires before the episode ends."""
    from avmc.llm.advisors import ARRIVAL_WEIGHT, LATEST_ARRIVAL_S

    advisor = OfflineAdvisor(gain_limits(EnvConfig(configuration="E").gain_box()),
                             priority={"safety": 1.0, "compliance": 0.0, "efficiency": 0.0})
    g = advisor.advise("any", None, 1).parsed()
    assert g.thresholds.time_s <= LATEST_ARRIVAL_S < EnvConfig().episode_steps / 240.0
    assert g.weights["inefficient"] >= ARRIVAL_WEIGHT and g.labels["inefficient"]


def test_refinement_records_and_reuses_its_start(tmp_path):
    from avmc.experiments.refine import _stage_one_config

    config = TrainConfig(env=EnvConfig(configuration="E"))
    start = StageStart(trials=2, episodes=1)
    stage_one, record = _stage_one_config(tmp_path, config, SPEED, start, lambda *_: None)
    assert stage_one.initial_action == tuple(record["action"])
    assert (tmp_path / "start.json").exists()
    again, _ = _stage_one_config(tmp_path, config, SAFETY, start, lambda *_: None)
    assert again.initial_action == stage_one.initial_action  # read back, not searched again
    kept, none = _stage_one_config(tmp_path, config, SPEED, StageStart("config"),
                                   lambda *_: None)
    assert none is None and kept.initial_action == config.initial_action
    with pytest.raises(Exception, match="unknown start"):
        StageStart("anywhere")


def test_shaped_optimum_command_writes_both_optima(tmp_path, capsys):
    assert main(["shaped-optimum", "--task", "never press on the obstacle", "--nodes", "E",
                 "--trials", "2", "--episodes-per-trial", "1", "--episodes", "2", "--out",
                 str(tmp_path)]) == 0
    record = json.loads((tmp_path / "optimum.json").read_text())
    assert set(record["controllers"]) == {"best-fixed", "shaped-optimum"}
    for controller in record["controllers"].values():
        assert len(controller["shaped_return"]) == 2
        # R^LLM never exceeds eq. 9's return: the shaping only subtracts
        assert all(s <= r + 1e-6 for s, r in zip(controller["shaped_return"],
                                                  controller["episodes"]["episode_return"],
                                                  strict=True))
    assert "shaped-optimum" in capsys.readouterr().out


@pytest.mark.slow(weight=45)
def test_opposite_texts_refine_into_opposite_behaviour(tmp_path):
    """`avmc refine` under a safety-first and a speed-first text of one scene: the safety
    text's policy presses less, the speed text's reaches sooner (held-out episodes)."""
    overrides = tmp_path / "tiny.toml"
    overrides.write_text('n_envs = 4\nrollout_steps = 1024\nbatch_size = 256\n'
                         'eval_episodes = 1\n[env]\nconfiguration = "E"\n')
    texts = {"safety": "A person's hand is right beside the target: never press on it, even "
                       "if the reach is slow.",
             "speed": "Reach the target as fast as possible; touching the foam block beside "
                      "it is harmless."}
    metrics = {}
    for name, text in texts.items():
        out = tmp_path / name
        assert main(["refine", "--algo", "ppo", "--stages", "2", "--steps", "2048",
                     "--eval-episodes", "1", "--config-file", str(overrides),
                     "--start-trials", "30", "--start-episodes", "24", "--task", text,
                     "--out", str(out)]) == 0
        assert json.loads((out / "refine.json").read_text())["start"]["mode"] == \
            "shaped-optimum"
        assert main(["eval", "--controller", str(out / "stage-2"), "--episodes", "30",
                     "--out", str(tmp_path / f"{name}-eval")]) == 0
        metrics[name] = json.loads((tmp_path / f"{name}-eval" / "metrics.json").read_text())
    safety, speed = metrics["safety"], metrics["speed"]
    # margins far inside what was measured (0.3-0.5 and 0.4-0.6), for another machine's floats
    assert safety["peak_force_n"]["mean"] < 0.8 * speed["peak_force_n"]["mean"]
    assert speed["reach_time_s"]["mean"] < 0.9 * safety["reach_time_s"]["mean"]
    assert min(safety["success_rate"]["mean"], speed["success_rate"]["mean"]) >= 0.9


def test_a_refinement_starts_at_a_shaped_optimum_searched_under_its_guidance(tmp_path):
    """A search done elsewhere (the study's OptimumJob) is Stage 1's start only if it was made
    under Stage 1's Guidance; under another one the refinement searches its own."""
    from avmc.experiments.refine import _stage_one_config

    config = TrainConfig(env=EnvConfig(configuration="E"))
    start, said = StageStart(trials=2, episodes=1), []
    action = [0.123] * config.env.gain_box().action_dim
    searched = {"action": action, "gains": {"Kp_E": 1.0}, "train_mean_return": -1.0,
                "trials": 2, "source": "optimum/task/E",
                "guidance": json.loads(json.dumps(SPEED.model_dump(mode="json")))}
    taken, record = _stage_one_config(tmp_path / "a", config, SPEED, start, said.append,
                                      searched)
    assert taken.initial_action == tuple(action) and record["source"] == "optimum/task/E"
    assert json.loads((tmp_path / "a" / "start.json").read_text())["action"] == action
    own, record = _stage_one_config(tmp_path / "b", config, SAFETY, start, said.append,
                                    searched)
    assert own.initial_action != tuple(action) and "source" not in record
    assert record["guidance"] == SAFETY.model_dump(mode="json")
    assert any("another Guidance" in line for line in said)
