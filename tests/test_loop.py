"""The compiled closed loop (envs/loop.py): an env step in one compiled call, and an episode of
a gain law in one, are what the env's Python composition of the same step (Scene.step's four
calls, the VMC, eq. 5 and eq. 9 from Python: ``scene.native = False``) makes, bit for bit, and
the env is left as those steps leave it."""

import numpy as np
import pytest

from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.evaluation.episode import run_episode
from avmc.evaluation.fixed_gains import constant_policy
from avmc.experiments.schedules import LAWS, GainLaw, law_env
from avmc.robot import native
from avmc.robot.scenario import sample_scenarios

pytestmark = pytest.mark.skipif(not native.AVAILABLE, reason="libmujoco not found")

FIELDS = ("time_s", "error_m", "force_rep_n", "reward", "reward_terms", "gains", "torque_nm",
          "observations", "segment_starts")


def _stepped(policy):
    """The same policy without ``gain_law``: its episodes go through env.step."""
    return lambda obs: policy(obs)


def _python(env: ReachEnv) -> ReachEnv:
    """``env`` stepping through its Python composition of the step."""
    env.scene.native = False
    return env


def _assert_same(compiled, stepped):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(compiled, name), getattr(stepped, name),
                                      err_msg=name)
    assert compiled.unstable == stepped.unstable


def _state(env: ReachEnv) -> list:
    snapshot = env.snapshot()
    return [snapshot["physics"], snapshot["steps"], snapshot["error_m"], snapshot["last_obs"],
            snapshot["delay"][0], snapshot["delay"][1], env.last_torque_nm,
            env.last_gain_values, env.scene.obstacle_force_n, env.nodes.jacobian]


SETTINGS = {
    "posture-task, 4-6-E": {},
    "literal, E": {"reading": "literal", "configuration": "E"},
    "ik-task, 6-E": {"reading": "ik-task", "configuration": "6-E"},
    "fragile": {"family": "fragile"},
    "dynamic": {"family": "dynamic"},
    "every extra observed": {"obstacle_observation": True, "observe_contact_force": True,
                             "observe_joint_torques": True, "observe_time": True},
    "coordination held": {"coordination_override": (0.4, 0.3)},
}


@pytest.mark.parametrize("settings", SETTINGS.values(), ids=SETTINGS.keys())
def test_a_constant_episode_compiled_is_the_stepped_one_bit_for_bit(settings):
    pair = [ReachEnv(**settings), _python(ReachEnv(**settings))]
    assert pair[0].runs_compiled and not pair[1].runs_compiled
    scenarios = sample_scenarios(4, 0, "train", pair[0].distribution)
    actions = np.random.default_rng(1).uniform(-1, 1, (4, pair[0].action_space.shape[0]))
    pressed = jumped = False
    for scenario, action in zip(scenarios, actions, strict=True):
        policy = constant_policy(action)
        compiled = run_episode(pair[0], policy, scenario)
        stepped = run_episode(pair[1], _stepped(policy), scenario)
        _assert_same(compiled, stepped)
        for a, b in zip(_state(pair[0]), _state(pair[1]), strict=True):
            np.testing.assert_array_equal(a, b)
        pressed |= compiled.force_rep_n.max() > 0.0
        jumped |= compiled.segment_starts.size > 0
    assert pressed  # the obstacles' reaction is in the comparison
    if settings.get("family") == "dynamic":
        assert jumped and pair[0].scenario.delay_steps >= 0


@pytest.mark.parametrize("family", ["paper", "fragile", "dynamic"])
def test_a_gain_law_compiled_is_the_law_called_each_step(family):
    base = ReachEnv(family=family).config
    for law in LAWS:
        if "fragility" in law and family != "fragile":
            continue
        env = ReachEnv(config=law_env(law, base))
        rng = np.random.default_rng(len(law))
        coefficients = rng.uniform(-1, 1, (env.action_space.shape[0], 1 + len(LAWS[law])))
        coefficients[2 * env.configuration.n_nodes:] = 0.0  # alpha, beta 0.5: the hand moves
        policy = GainLaw(law, env.layout, coefficients)
        scenario = sample_scenarios(1, 3, "train", env.distribution)[0]
        compiled = run_episode(env, policy, scenario)
        _assert_same(compiled, run_episode(_python(ReachEnv(config=env.config)), policy,
                                           scenario))
        _assert_same(compiled, run_episode(env, _stepped(policy), scenario))  # env.step
        if {"distance", "speed", "time"} & set(LAWS[law]):  # features that move every episode
            assert np.ptp(compiled.gains, axis=0).max() > 0.0


def test_an_unstable_episode_ends_the_same_compiled(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo's warning log
    pair = [ReachEnv(stiffness_range_n_per_m=(1e9, 1e10), damping_range_n_s_per_m=(1e7, 1e8))
            for _ in range(2)]
    _python(pair[1])
    for env in pair:
        env.scene.model.jnt_actfrcrange[:] = [-1e12, 1e12]
        env.vmc.torque_limit_nm[:] = 1e12
    scenario = sample_scenarios(1, 0, "train", pair[0].distribution)[0]
    policy = constant_policy(np.ones(8))
    compiled = run_episode(pair[0], policy, scenario)
    _assert_same(compiled, run_episode(pair[1], _stepped(policy), scenario))
    assert compiled.unstable and len(compiled.reward) < 600 and compiled.reward[-1] < -1.0
    with pytest.raises(RuntimeError, match="ended"):  # aborted as the env's own step aborts
        pair[0].step(np.zeros(8, dtype=np.float32))


def test_a_non_finite_action_is_the_envs_to_flag():
    env = ReachEnv()
    scenario = sample_scenarios(1, 0, "train", env.distribution)[0]
    trace = run_episode(env, constant_policy(np.full(8, np.nan)), scenario)
    assert trace.unstable and len(trace.reward) == 1


FALLBACKS = {
    "energy tank": {"safety_filter": "tank"},
    "sensor noise": {"disturbances": {"position_noise_m": 0.001}},
    "a push": {"disturbances": {"push_impulse_n_s": 2.0}},
    "stored energy in info": {"report_stored_energy": True},
    "held actions": {"control_every": 2},
}


@pytest.mark.parametrize("settings", FALLBACKS.values(), ids=FALLBACKS.keys())
def test_what_the_kernels_leave_to_python_steps_in_python(settings):
    pair = [ReachEnv(config=EnvConfig(**settings)) for _ in range(2)]
    env = pair[0]
    assert not env.runs_compiled
    scenario = sample_scenarios(1, 0, "train", env.distribution)[0]
    policy = constant_policy(np.zeros(env.action_space.shape[0]))
    for e in pair:  # the noise and the push draw from the env's generator
        e.reset(seed=0)
    _assert_same(run_episode(pair[0], policy, scenario),
                 run_episode(pair[1], _stepped(policy), scenario))
    with pytest.raises(RuntimeError, match="runs_compiled"):
        env.play_law(np.zeros((env.action_space.shape[0], 1)), np.zeros(0, np.int64))


def test_without_the_native_step_the_episode_steps_in_python():
    env = _python(ReachEnv())
    assert not env.runs_compiled
    scenario = sample_scenarios(1, 0, "train", env.distribution)[0]
    policy = constant_policy(np.zeros(8))
    _assert_same(run_episode(env, policy, scenario),
                 run_episode(ReachEnv(), policy, scenario))


# the dynamic family (a delay line, entering obstacles, a jump) in the fast tier, the rest slow
STEP_SETTINGS = [pytest.param(v, id=k, marks=() if k == "dynamic" else pytest.mark.slow)
                 for k, v in SETTINGS.items()]


@pytest.mark.parametrize("settings", STEP_SETTINGS)
def test_an_env_step_compiled_is_the_python_step_bit_for_bit(settings):
    """Random actions (float32 and float64), through the target's jump where the family has
    one; the info dicts equal, key for key, and the env's state after each step."""
    pair = [ReachEnv(**settings), _python(ReachEnv(**settings))]
    rng = np.random.default_rng(2)
    for seed, dtype in ((0, np.float32), (1, np.float64)):
        outs = [env.reset(seed=seed) for env in pair]
        assert np.array_equal(outs[0][0], outs[1][0])
        actions = rng.uniform(-1, 1, (700, pair[0].action_space.shape[0])).astype(dtype)
        for action in actions:
            steps = [env.step(action) for env in pair]
            (obs, reward, terminated, truncated, info), python = steps
            np.testing.assert_array_equal(obs, python[0])
            assert (reward, terminated, truncated) == python[1:4]
            assert info.keys() == python[4].keys()
            for key, value in info.items():
                np.testing.assert_array_equal(value, python[4][key], err_msg=key)
            for a, b in zip(_state(pair[0]), _state(pair[1]), strict=True):
                np.testing.assert_array_equal(a, b)
            if terminated or truncated:
                outs = [env.reset() for env in pair]
                assert np.array_equal(outs[0][0], outs[1][0])


def test_a_restored_episode_steps_on_compiled_as_in_python():
    """snapshot / restore mid-episode and a jump (dynamic family): the bound arrays follow."""
    pair = [ReachEnv(family="dynamic"), _python(ReachEnv(family="dynamic"))]
    action = np.full(8, 0.3, dtype=np.float32)
    for env in pair:
        env.reset(seed=4)
        for _ in range(100):
            env.step(action)
    snapshot = pair[0].snapshot()
    for env in pair:
        env.restore(snapshot)
    for _ in range(500):
        a, b = (env.step(action) for env in pair)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1]
        if a[3]:
            break
    assert a[3] and pair[0].elapsed_steps == 600


def test_stepping_past_the_time_limit_steps_in_python():
    """The compiled loop's trace holds one episode: a step beyond it goes through Python."""
    env = ReachEnv()
    env.reset(seed=0)
    for _ in range(600):
        *_, truncated, _ = env.step(np.zeros(8, dtype=np.float32))
    assert truncated
    obs, _, _, truncated, info = env.step(np.zeros(8, dtype=np.float32))
    assert truncated and np.isfinite(obs).all() and env.elapsed_steps == 601


def test_bind_refuses_an_array_it_would_misread():
    from avmc.envs.loop import bind

    env = ReachEnv()
    env.reset(seed=0)
    groups = list(env._loop_groups())
    groups[1] = (*groups[1][:3], groups[1][3].astype(np.float32), *groups[1][4:])
    with pytest.raises(ValueError, match="entry 11"):
        bind(tuple(groups))
    groups = list(env._loop_groups())
    groups[1] = (groups[1][0].T, *groups[1][1:])  # not contiguous
    with pytest.raises(ValueError, match="not contiguous"):
        bind(tuple(groups))


def test_play_law_refuses_an_episode_it_cannot_play():
    env = ReachEnv()
    law = (np.zeros((8, 1)), np.zeros(0, dtype=np.int64))
    with pytest.raises(RuntimeError, match="reset"):
        env.play_law(*law)
    env.reset(seed=0)
    arrays, unstable, _ = env.play_law(*law)
    assert len(arrays[3]) == 600 and not unstable
    with pytest.raises(RuntimeError, match="time limit"):
        env.play_law(*law)


def test_the_tables_indices_name_its_layout():
    from avmc.envs import loop

    layout = loop.LAYOUT
    assert len(layout) == loop.PER_OBSTACLE + 1
    assert layout[loop.LOG_SCALE] == loop.B1 and layout[loop.VALUES] == loop.F1
    assert layout[loop.JACOBIAN] == loop.F2 and layout[loop.DELAY_LINE] == loop.F2
    assert layout[loop.ENTRIES + 7] == loop.I1
    assert layout[loop.NATIVE] == layout[loop.NATIVE + 1] == loop.ADDRESS
    assert layout[loop.NATIVE + 9] == loop.B2 and layout[loop.NATIVE + 21] == loop.WARNINGS
    assert layout[loop.SITE_CHAIN] == loop.B2 and layout[loop.TARGET] == loop.F1
    assert layout[loop.EXTRAS_AT] == layout[loop.HAND_ROWS] == loop.I1
    assert layout[loop.OBSERVATIONS] == loop.F32_2 and layout[loop.TERMS] == loop.F2
    env = ReachEnv()
    env.reset(seed=0)
    groups = env._loop_groups()
    assert [len(g) if isinstance(g, tuple) else 1 for g in groups] == [
        len(loop.BOX), len(loop.VMC), 1, len(loop.MOTION), len(loop.SCENE), len(loop.SENSOR),
        len(loop.EXTRAS), 1, len(loop.TRACE)]
