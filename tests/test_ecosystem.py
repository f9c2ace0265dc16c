"""The env, the evaluator and the CLI as the Gymnasium / SB3 ecosystem expects them."""

import copy
import json
import pickle
import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import avmc
from avmc.cli import main
from avmc.envs.reach import ReachEnv

EXTRAS_OPTIONS = {"obstacle_observation": True, "observe_contact_force": True,
                  "observe_joint_torques": True, "observe_time": True,
                  "obstacle_cost_range": (0.01, 100.0), "observe_obstacle_cost": True}


def _actions(env: ReachEnv, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, env.action_space.shape).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("settings", [{"configuration": "E"},
                                      {"safety_filter": "tank",
                                       "disturbances": {"push_impulse_n_s": 2.0}}])
def test_a_copy_or_an_unpickled_env_steps_identically(settings):
    env = ReachEnv(**settings, render_mode="rgb_array")
    for fresh in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        assert fresh.config == env.config
    env.reset(seed=3)
    for action in _actions(env, 40):
        env.step(action)
    env.render()  # a renderer is not part of the copy
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for action in _actions(env, 60, seed=1):
        obs, reward, *_ = env.step(action)
        for other in copies:
            other_obs, other_reward, *_ = other.step(action)
            np.testing.assert_array_equal(other_obs, obs)
            assert other_reward == reward
    obs, _ = env.reset()
    for other in copies:  # the random stream is copied too
        np.testing.assert_array_equal(other.reset()[0], obs)
    env.close()


@pytest.mark.parametrize("configuration", ["E", "6-E", "4-6-E"])
def test_gymnasiums_checker_passes_without_a_warning(configuration):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(avmc.ENV_ID, configuration=configuration, **EXTRAS_OPTIONS)
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        for action in _actions(env.unwrapped, 200):
            obs, _, terminated, truncated, _ = env.step(action)
            assert env.observation_space.contains(obs)
            if terminated or truncated:
                obs, _ = env.reset()


@pytest.mark.parametrize("settings, horizon, fps", [({}, 600, 240),
                                                    ({"control_every": 4}, 150, 60),
                                                    ({"episode_steps": 900}, 900, 240)])
def test_the_env_says_its_horizon_and_frame_rate_and_ends_there(settings, horizon, fps):
    env = gym.make(avmc.ENV_ID, **settings)
    assert env.spec.max_episode_steps is None  # no TimeLimit that could end it elsewhere
    assert env.unwrapped.max_episode_steps == horizon
    assert env.metadata["render_fps"] == fps
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        if terminated or truncated:
            break
    assert steps == horizon and truncated
    held = gym.make(avmc.ENV_ID, control_every=4)
    assert held.metadata["render_fps"] == 60  # one frame per 1/60 s step


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_runs_in_both_modes(mode):
    envs = gym.make_vec(avmc.ENV_ID, num_envs=2, vectorization_mode=mode, configuration="E")
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 12)
    obs, reward, *_ = envs.step(np.zeros((2, 2), np.float32))
    assert obs.shape == (2, 12) and np.isfinite(reward).all()
    envs.close()


@pytest.mark.slow(weight=20)
def test_async_rendering_after_the_parent_rendered_spawns_or_says_so(tmp_path):
    """MuJoCo's EGL context does not survive fork: a forked worker's renderer would hang, so
    it says so in one error naming spawn; spawned workers render (a fresh interpreter, so that
    the parent's render happens here and not in another test)."""
    script = tmp_path / "vec.py"
    script.write_text('''
import sys, gymnasium as gym, avmc
def main(context):
    env = gym.make(avmc.ENV_ID, render_mode="rgb_array"); env.reset(seed=0); env.render()
    vec = gym.make_vec(avmc.ENV_ID, num_envs=2, vectorization_mode="async",
                       render_mode="rgb_array", vector_kwargs={"context": context})
    vec.reset(seed=0)
    try:
        print("frames", [f.shape for f in vec.render()])
    except RuntimeError as err:
        print("refused", "spawn" in str(err))
    vec.close()
if __name__ == "__main__":
    main(sys.argv[1])
''')
    env = {**__import__("os").environ, "MUJOCO_GL": "egl"}
    for context, said in (("fork", "refused True"), ("spawn", "frames [(480, 640, 3)")):
        done = subprocess.run([sys.executable, str(script), context], capture_output=True,
                              text=True, timeout=120, env=env)
        assert said in done.stdout, (context, done.stdout, done.stderr[-2000:])


def test_record_video_writes_a_file_with_the_video_extra(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make(avmc.ENV_ID, configuration="E", episode_steps=48,
                               control_every=4, render_mode="rgb_array"),
                      str(tmp_path / "videos"), episode_trigger=lambda _: True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        done = terminated or truncated
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


@pytest.mark.slow
def test_a_users_sac_run_evaluates_through_the_cli_and_the_api(tmp_path, capsys):
    """SB3's SAC with its VecNormalize, trained on gym.make(ENV_ID), saved as a bare zip."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from avmc.envs.config import EnvChoice
    from avmc.experiments.controllers import resolve_controller

    venv = VecNormalize(DummyVecEnv([lambda: gym.make(avmc.ENV_ID, configuration="E")]),
                        norm_reward=False)
    model = SAC("MlpPolicy", venv, learning_starts=50, buffer_size=1000, batch_size=32,
                policy_kwargs={"net_arch": [32]}, seed=0, device="cpu")
    model.learn(300)
    model.save(tmp_path / "sac.zip")
    venv.save(tmp_path / "sac_vecnormalize.pkl")
    assert main(["eval", "--controller", str(tmp_path / "sac.zip"), "--episodes", "2",
                 "--out", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr()
    assert "on E:" in out.out and "note" not in out.err
    controller = resolve_controller(str(tmp_path / "sac.zip"), EnvChoice())
    assert controller.algo == "sac" and controller.env.configuration == "E"
    assert controller.described[0]["normalisation"].endswith("sac_vecnormalize.pkl")
    result = avmc.evaluate(controller.factories[0], controller.env, 2, 0, policy_needs_env=True)
    assert len(result.episodes) == 2
    stats = (tmp_path / "sac_vecnormalize.pkl").rename(tmp_path / "elsewhere.pkl")
    # without its statistics a bare zip is refused: it may have been trained on normalised
    # observations, and would then be evaluated wrong without a word
    eval2 = ["eval", "--controller", str(tmp_path / "sac.zip"), "--episodes", "1",
             "--out", str(tmp_path / "eval2")]
    assert main(eval2) == 2
    err = capsys.readouterr().err
    assert "--vecnormalize FILE" in err and len(err.strip().splitlines()) == 1
    assert main([*eval2, "--vecnormalize", str(stats)]) == 0
    record = json.loads((tmp_path / "eval2" / "metrics.json").read_text())
    assert record["controllers"][0]["normalisation"] == str(stats)
    assert main([*eval2, "--vecnormalize", "none", "--overwrite"]) == 0
    assert main([*eval2, "--vecnormalize", str(tmp_path / "gone.pkl"), "--overwrite"]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.slow(weight=5)
def test_a_run_whose_normalisation_is_gone_is_refused(tmp_path, capsys):
    from stable_baselines3 import PPO

    from avmc.evaluation.records import write_json
    from avmc.rl.config import build_config

    run = tmp_path / "run"
    run.mkdir()
    env = ReachEnv(configuration="E")
    PPO("MlpPolicy", env, n_steps=64, batch_size=32, device="cpu").save(run / "model.zip")
    config = build_config({"env": {"configuration": "E"}})
    write_json(run / "config.json", config.model_dump(mode="json"))
    assert main(["eval", "--controller", str(run), "--episodes", "1",
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "vecnormalize.pkl is missing" in err and len(err.strip().splitlines()) == 1


def test_the_cli_names_an_unknown_option_and_has_a_version(capsys):
    assert main(["--bogus"]) == 2
    assert "'--bogus'" in capsys.readouterr().err
    assert main(["eval", "--bogus"]) == 2
    err = capsys.readouterr().err
    assert "'--bogus'" in err and "--out" not in err
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and avmc.__version__ in capsys.readouterr().out


def test_every_option_has_help():
    import argparse

    from avmc.cli import build_parser

    missing = []

    def walk(parser, name):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, child in action.choices.items():
                    walk(child, f"{name} {sub}")
            elif not action.help:
                missing.append(f"{name} {action.option_strings or action.dest}")

    walk(build_parser(), "avmc")
    assert not missing


BLOCKER = Path(__file__).with_name("without_extras.py")


@pytest.mark.slow  # eleven interpreters: the development loop has the probe instead
@pytest.mark.parametrize("argv", [
    ["train", "--steps", "100"], ["refine", "--steps", "100"], ["tune-baseline"],
    ["schedule"], ["robustness", "--episodes", "1"], ["render"], ["advise"],
    ["shaped-optimum"], ["reproduce", "--scale", "smoke"], ["plot", "curves", "x"],
    ["train-reader"]])
def test_without_the_extras_every_command_names_the_one_it_needs(tmp_path, argv):
    out = "v.mp4" if argv[0] == "render" else ("x.npz" if argv[0] == "train-reader"
                                                else str(tmp_path / "out"))
    if argv[0] == "plot":
        argv = [*argv, "--out", str(tmp_path / "c.png")]
    elif argv[0] != "advise":
        argv = [*argv, "--out", out]
    done = subprocess.run([sys.executable, str(BLOCKER), *argv], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "pip install 'avmc[" in lines[0], done.stderr
    assert not (tmp_path / "out").exists()  # refused before any work


@pytest.mark.slow(weight=20)
def test_a_ray_cluster_started_by_hand_runs_a_video_job(tmp_path):
    """`ray start --head` as a user starts it (its workers do not inherit the driver's
    MUJOCO_GL), then a study's video job through its address; the head is stopped by its own
    process id."""
    import os
    import signal
    import socket
    import time

    ray = pytest.importorskip("ray")
    from avmc.experiments.jobs import run_jobs
    from avmc.experiments.study import VideoJob

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    import shutil
    import tempfile

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    sessions = tempfile.mkdtemp(prefix="ray")  # short: Ray's sockets live under it
    # Ray's token authentication (on by default in recent Ray): the user's first step, as the
    # README says; it writes ~/.ray/auth_token only where none exists (ray.init does the same)
    try:
        from ray._raylet import AuthenticationMode, get_authentication_mode
        token_auth = get_authentication_mode() == AuthenticationMode.TOKEN
    except ImportError:  # a Ray from before token authentication
        token_auth = False
    if token_auth:
        subprocess.run([str(Path(sys.executable).with_name("ray")), "get-auth-token",
                        "--generate"], env=env, capture_output=True, check=True, timeout=120)
    log = (tmp_path / "head.log").open("w")
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         f"--port={port}", "--num-cpus=1", "--include-dashboard=false",
         "--disable-usage-stats", f"--temp-dir={sessions}"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in (tmp_path / "head.log").read_text():
            assert time.monotonic() < deadline and head.poll() is None, \
                (tmp_path / "head.log").read_text()[-2000:]
            time.sleep(1)
        job = VideoJob("hand-tuned-E", "E", baseline="hand-tuned")
        summary = run_jobs([job], tmp_path / "study", "ray", 1, f"127.0.0.1:{port}",
                           log=lambda *_: None)
        assert summary.done == [job.id], summary
        assert (tmp_path / "study" / "jobs" / job.id / "episode.mp4").stat().st_size > 1000
    finally:
        ray.shutdown()
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGKILL)  # the head and every process it started
        head.wait(timeout=60)
        log.close()
        shutil.rmtree(sessions, ignore_errors=True)


@pytest.mark.slow(weight=30)
def test_a_base_only_install_names_the_extra_of_every_command(tmp_path):
    """A real virtualenv with the base package only (no extras, no torch): every command
    either works or is one line naming its extra, exit 2; reproduce stops at once."""
    import os
    import time

    root = Path(__file__).resolve().parents[1]
    venv = tmp_path / "base"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    uv = Path(sys.executable).parent / "uv"  # what `make install` installs with; else pip
    install = ([str(uv), "pip", "install", "--quiet", "--python", str(venv / "bin" / "python")]
               if uv.exists() else [str(venv / "bin" / "pip"), "install", "--quiet"])
    subprocess.run([*install, "-e", str(root)], check=True, capture_output=True, timeout=600)
    avmc_bin = str(venv / "bin" / "avmc")
    # the fresh venv has no bytecode: the first command writes what it compiles to one folder
    # and the other thirteen read it (where PYTHONDONTWRITEBYTECODE is set, each compiled again)
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"},
           "MUJOCO_GL": "egl", "PYTHONPYCACHEPREFIX": str(tmp_path / "bytecode")}
    out = tmp_path / "out"
    works = [["eval", "--episodes", "1", "--out", str(out / "eval")], ["--version"],
             ["sweep", "--reading", "literal", "--episodes", "1", "--out", str(out / "sweep")]]
    named = [["train", "--steps", "100", "--out", str(out / "t")],
             ["refine", "--out", str(out / "r")], ["tune-baseline", "--out", str(out / "tb")],
             ["schedule", "--out", str(out / "s")], ["advise"],
             ["certify", "--controller", str(out), "--out", str(out / "c")],
             ["render", "--out", str(out / "v.mp4")],
             ["robustness", "--out", str(out / "rb")],
             ["plot", "curves", str(out), "--out", str(out / "c.png")],
             ["shaped-optimum", "--out", str(out / "so")],
             ["reproduce", "--scale", "smoke", "--out", str(out / "study")]]
    for argv in works:
        done = subprocess.run([avmc_bin, *argv], capture_output=True, text=True, env=env,
                              timeout=300)
        assert done.returncode == 0, (argv, done.stderr)
    for argv in named:
        start = time.monotonic()
        done = subprocess.run([avmc_bin, *argv], capture_output=True, text=True, env=env,
                              timeout=120)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, (argv, done.stderr)
        assert re.fullmatch(r"avmc: error: this needs (the '\w+' extra|the extras '\w+'(, '\w+')+)"
                            r" \(no module named '\w+'(, '\w+')*\): pip install 'avmc\[[\w,]+\]'",
                            lines[0]), (argv, lines)  # one wording, whichever command
        assert time.monotonic() - start < 60
    assert not (out / "study").exists()
    # the API's lazy names say the extra too
    done = subprocess.run([str(venv / "bin" / "python"), "-c", "import avmc; avmc.TrainConfig"],
                          capture_output=True, text=True, env=env, timeout=120)
    last = done.stderr.strip().splitlines()[-1]
    assert done.returncode == 1 and "ModuleNotFoundError" in last, done.stderr
    assert "avmc.TrainConfig needs the 'rl' extra" in last and "pip install 'avmc[rl]'" in last


def test_python_dash_m_avmc_and_dir_list_the_whole_api():
    done = subprocess.run([sys.executable, "-m", "avmc", "--version"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.startswith("avmc ")
    assert {"TrainConfig", "LyapunovPPO", "load_policy", "ReachEnv"} <= set(dir(avmc))


@pytest.mark.slow(weight=12)
def test_a_recurrent_ppo_is_evaluated_with_its_lstm_state(tmp_path, capsys):
    """sb3-contrib's RecurrentPPO: the evaluation carries the LSTM state from step to step and
    starts it afresh each episode, as a rollout of its own predict(obs, state, episode_start)
    does (stateless calls would give other actions)."""
    sb3_contrib = pytest.importorskip("sb3_contrib")
    from avmc.envs.reach import ReachEnv
    from avmc.evaluation.episode import run_episode
    from avmc.rl.run import TrainedRun
    from avmc.robot.scenario import sample_scenarios

    env = ReachEnv(configuration="E", episode_steps=60)
    model = sb3_contrib.RecurrentPPO("MlpLstmPolicy", env, n_steps=32, batch_size=32,
                                     policy_kwargs={"lstm_hidden_size": 16}, seed=0,
                                     device="cpu")
    model.save(tmp_path / "rppo.zip")
    policy = TrainedRun.open(tmp_path / "rppo.zip").policy()
    scenario = sample_scenarios(1, 0, "eval", env.distribution)[0]
    actions, state, start = [], None, np.ones(1, bool)
    obs, _ = env.reset(options={"scenario": scenario})
    stateless = []
    for _ in range(20):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        stateless.append(model.predict(obs, deterministic=True)[0])
        actions.append(action)
        start = np.zeros(1, bool)
        obs, *_ = env.step(action)
    recorded = []

    def recording(obs):
        recorded.append(policy(obs))
        return recorded[-1]

    recording.reset = policy.reset
    for _ in range(2):  # twice: the second episode starts from a fresh state too
        recorded.clear()
        run_episode(env, recording, scenario)
        assert np.allclose(recorded[:20], actions, atol=1e-6)
    assert not np.allclose(stateless, actions, atol=1e-6)
    assert main(["eval", "--controller", str(tmp_path / "rppo.zip"), "--vecnormalize", "none",
                 "--episodes", "1", "--out", str(tmp_path / "eval")]) == 0


def test_the_command_lines_family_and_reading_are_keywords_of_gym_make():
    from avmc.envs.config import EnvChoice

    env = gym.make(avmc.ENV_ID, family="fragile", reading="literal", configuration="E",
                   torque_limit="franka")
    expected = EnvChoice(family="fragile", reading="literal", configuration="E",
                         settings={"torque_limit": "franka"}).apply()
    assert env.unwrapped.config == expected != ReachEnv().config
    assert copy.deepcopy(env.unwrapped).config == expected
    assert gym.make(avmc.ENV_ID, reading="literal").unwrapped.config == EnvChoice(
        reading="literal").apply()
    with pytest.raises(avmc.InputError, match="unknown task family"):
        gym.make(avmc.ENV_ID, family="sturdy")
