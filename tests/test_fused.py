"""The fused learner (rl/fused.py): the same algorithm as SB3's loops, step for step."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import configure_logger

from avmc.rl.config import build_config
from avmc.rl.fused import FusedLearner, FusedPPO, mlp_forward, numpy_policy, torch_parameters
from avmc.rl.lyapunov import LyapunovPPO
from avmc.rl.train import build_model, make_vec_env

FAST = {"n_envs": 4, "rollout_steps": 512, "batch_size": 128, "n_epochs": 3,
        "env": {"configuration": "E", "episode_steps": 100}, "eval_every": 10**9,
        "eval_episodes": 1, "checkpoint_every": 10**9}


class _NoCallback(BaseCallback):
    def _on_step(self) -> bool:
        return True


def _model_after_one_rollout(overrides: dict, tmp_path: Path):
    config = build_config({**FAST, **overrides})
    model = build_model(config, make_vec_env(config, 0), tmp_path)
    model.tensorboard_log = None
    model._setup_learn(config.rollout_steps, None)
    model.set_logger(configure_logger(0, None, "", False))
    callback = _NoCallback()
    callback.init_callback(model)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return model


def _state(model) -> tuple:
    return (copy.deepcopy(model.policy.state_dict()),
            copy.deepcopy(model.policy.optimizer.state_dict()),
            copy.deepcopy(model.rollout_buffer))


def _restore(model, state) -> None:
    policy, optimizer, buffer = copy.deepcopy(state)
    model.policy.load_state_dict(policy)
    model.policy.optimizer.load_state_dict(optimizer)
    model.rollout_buffer = buffer


@pytest.mark.slow(weight=3)
def test_fused_update_takes_the_steps_sb3s_update_takes(tmp_path):
    """From one state and one random stream, SB3's train() and the compiled update end at the
    same parameters (float32 rounding apart) and log the same statistics."""
    model = _model_after_one_rollout({}, tmp_path)
    assert isinstance(model, FusedPPO) and model._fused_ok()
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    state = _state(model)
    np.random.seed(3)  # noqa: NPY002 - the stream SB3's RolloutBuffer.get draws from
    PPO.train(model)
    sb3 = {k: v.clone() for k, v in model.policy.state_dict().items()}
    sb3_logged = dict(model.logger.name_to_value)
    sb3_adam = model.policy.optimizer.state_dict()["state"]
    _restore(model, state)
    np.random.seed(3)  # noqa: NPY002
    FusedLearner.train(model)
    fused = model.policy.state_dict()
    moved = max(float((sb3[k] - before[k]).abs().max()) for k in before)
    apart = max(float((fused[k] - sb3[k]).abs().max()) for k in before)
    assert moved > 1e-3  # 12 Adam steps moved the policy ...
    assert apart < 0.02 * moved  # ... and both learners moved it to the same place
    fused_adam = model.policy.optimizer.state_dict()["state"]
    for key in sb3_adam:
        assert float(fused_adam[key]["step"]) == float(sb3_adam[key]["step"]) == 12
    for key in ("train/value_loss", "train/policy_gradient_loss", "train/clip_fraction",
                "train/explained_variance", "train/std"):
        assert model.logger.name_to_value[key] == pytest.approx(sb3_logged[key], rel=0.05,
                                                                abs=1e-3), key


def test_fused_rollout_stores_what_the_torch_policy_computes(tmp_path):
    """The NumPy rollout's values and log-probabilities are the SB3 policy's own."""
    model = _model_after_one_rollout({}, tmp_path)
    buffer = model.rollout_buffer
    obs = th.as_tensor(buffer.observations.reshape(-1, buffer.obs_shape[0]))
    actions = th.as_tensor(buffer.actions.reshape(-1, buffer.action_dim))
    with th.no_grad():
        values, log_prob, _ = model.policy.evaluate_actions(obs, actions)
    np.testing.assert_allclose(buffer.values.reshape(-1), values.numpy().ravel(), atol=1e-4)
    np.testing.assert_allclose(buffer.log_probs.reshape(-1), log_prob.numpy(), atol=1e-3)
    # the actions are the policy's mean plus its std times unit noise
    mean, _ = numpy_policy(torch_parameters(model.policy))(obs.numpy())
    noise = (actions.numpy() - mean) / np.exp(torch_parameters(model.policy)["log_std"])
    assert abs(noise.mean()) < 0.1 and 0.9 < noise.std() < 1.1


def test_numpy_and_jax_forwards_agree():
    import jax.numpy as jnp

    model = FusedPPO("MlpPolicy", "Pendulum-v1", device="cpu")
    params = torch_parameters(model.policy)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    with th.no_grad():
        torch_mean = model.policy.get_distribution(th.as_tensor(obs)).distribution.mean.numpy()
    np.testing.assert_allclose(numpy_policy(params)(obs)[0], torch_mean, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mlp_forward(params, jnp.asarray(obs), jnp)[0]),
                               torch_mean, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("candidate", ["learned", "energy"])
def test_fused_critic_fit_equals_the_torch_loop(tmp_path, candidate):
    """The compiled Lyapunov critic fit (every epoch, the pin and the hinge) ends where the
    torch loop ends from the same state and the same minibatches."""
    model = _model_after_one_rollout({"algo": "lyapunov-ppo",
                                      "lyapunov": {"candidate": candidate}}, tmp_path)
    assert isinstance(model, LyapunovPPO)
    critic = copy.deepcopy(model.lyapunov_critic.state_dict())
    optimizer = copy.deepcopy(model.lyapunov_optimizer.state_dict())
    model.fused = False
    model.train_lyapunov_critic()
    torch_fit = {k: v.clone() for k, v in model.lyapunov_critic.state_dict().items()}
    model.lyapunov_critic.load_state_dict(critic)
    model.lyapunov_optimizer.load_state_dict(optimizer)
    model.fused = True
    assert model.train_lyapunov_critic() is None  # dispatched
    assert getattr(model, "_pending_critic", None) is not None
    model._sync_critic()
    fused_fit = model.lyapunov_critic.state_dict()
    moved = max(float((torch_fit[k] - critic[k]).abs().max()) for k in critic)
    apart = max(float((fused_fit[k] - torch_fit[k]).abs().max()) for k in critic)
    assert moved > 1e-3 and apart < 0.02 * moved


def test_the_critic_is_regressed_on_the_targets_of_its_own_observations(tmp_path):
    """SB3's update flattens the rollout buffer env-major; the critic's observations stay in
    the step-major order of its targets (they were mismatched until a fix, CHANGELOG.md)."""
    model = _model_after_one_rollout({"algo": "lyapunov-ppo", "learner": "sb3"}, tmp_path)
    rollout_obs = model.rollout_buffer.observations.copy()  # (n, e, d)
    PPO.train(model)  # flattens the buffer, as LyapunovPPO.train does before the critic fit
    assert model.rollout_buffer.observations.shape == (rollout_obs.shape[0] * rollout_obs.shape[1],
                                                       rollout_obs.shape[2])
    np.testing.assert_array_equal(model._critic_obs, rollout_obs.reshape(-1, rollout_obs.shape[-1]))
    assert model._lyapunov_targets.shape == rollout_obs.shape[:2]


@pytest.mark.slow
def test_a_dispatched_critic_fit_lands_before_the_critic_is_read_or_saved(tmp_path):
    config = build_config({**FAST, "algo": "lyapunov-ppo", "total_steps": 1024})
    model = build_model(config, make_vec_env(config, 0), tmp_path)
    model.tensorboard_log = None
    model.learn(1024)
    assert getattr(model, "_pending_critic", None) is not None  # the last fit is in flight
    model.save(tmp_path / "model.zip")
    assert getattr(model, "_pending_critic", None) is None
    assert np.isfinite(model.last_critic_loss)
    loaded = LyapunovPPO.load(tmp_path / "model.zip", device="cpu")
    for key, value in model.lyapunov_critic.state_dict().items():
        assert th.equal(loaded.lyapunov_critic.state_dict()[key], value)


@pytest.mark.slow
def test_sb3_learner_is_kept_and_both_save_models_plain_ppo_loads(tmp_path):
    """``learner: sb3`` trains with SB3's loops; both learners' zips load with PPO.load."""
    for learner in ("sb3", "fused"):
        config = build_config({**FAST, "learner": learner, "total_steps": 1024})
        model = build_model(config, make_vec_env(config, 0), tmp_path)
        model.tensorboard_log = None
        assert model._fused_ok() == (learner == "fused")
        model.learn(1024)
        model.save(tmp_path / f"{learner}.zip")
        loaded = PPO.load(tmp_path / f"{learner}.zip", device="cpu")
        obs = np.zeros((1, 12), np.float32)
        np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0],
                                   model.predict(obs, deterministic=True)[0], atol=1e-6)


@pytest.mark.slow
def test_gsde_falls_back_to_sb3s_loops(tmp_path):
    config = build_config({**FAST, "use_sde": True, "total_steps": 512})
    model = build_model(config, make_vec_env(config, 0), tmp_path)
    assert not model._fused_ok()
    model.tensorboard_log = None
    model.learn(512)
    assert model.num_timesteps == 512


@pytest.mark.slow(weight=9)
def test_starting_jax_leaves_numpys_global_stream_alone():
    """SB3 seeds np.random and the rollout draws from it: a resumed run that first starts
    JAX after its restore must draw what the uninterrupted run drew."""
    import subprocess
    import sys

    code = ("import numpy as np; np.random.seed(0); a = np.random.get_state()[2]; "
            "from avmc.rl.fused import _jax; _jax(); "
            "print(a == np.random.get_state()[2], np.random.random())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    np.random.seed(0)  # noqa: NPY002
    assert out == ["True", str(np.random.random())]  # noqa: NPY002


def test_the_numpy_evaluation_policy_is_sb3s_predict(tmp_path):
    """policy_from_model's NumPy path gives SB3's deterministic actions (clipped to the box)
    for both learners' policies after an update; a policy it does not cover (ReLU, SAC) gets
    SB3's predict."""
    from stable_baselines3 import SAC

    from avmc.rl.fused import deterministic_numpy_policy
    from avmc.rl.run import policy_from_model

    rng = np.random.default_rng(1)
    for algo in ("ppo", "lyapunov-ppo"):
        model = _model_after_one_rollout({"algo": algo}, tmp_path / algo)
        model.train()
        with th.no_grad():  # push some means past the box, so that the clip is exercised
            model.policy.action_net.bias.add_(th.linspace(-2.0, 2.0, model.action_space.shape[0]))
        vec_normalize = model.get_vec_normalize_env()
        act = policy_from_model(model, vec_normalize)
        obs = rng.normal(size=(64, model.observation_space.shape[0])) * 3
        ours = np.stack([act(o) for o in obs])
        sb3 = np.stack([model.predict(vec_normalize.normalize_obs(o), deterministic=True)[0]
                        for o in obs])
        assert np.abs(ours - sb3).max() < 1e-5, algo
        assert (np.abs(sb3) == 1.0).any()  # the clip was reached
        assert np.abs(act(obs) - sb3).max() < 1e-5  # a batch too
    env = model.env
    relu = PPO("MlpPolicy", env, policy_kwargs={"activation_fn": th.nn.ReLU}, device="cpu")
    assert deterministic_numpy_policy(relu.policy) is None
    sac = SAC("MlpPolicy", env, buffer_size=100, device="cpu")
    assert deterministic_numpy_policy(sac.policy) is None
    assert policy_from_model(sac, None)(obs[0]).shape == env.action_space.shape
