"""The fused learner: SB3's PPO update as one compiled JAX program, and a lean rollout.

Stable-Baselines3 spends five to six times the simulator's time on its own work here: each of
PPO's 80 minibatch steps per update (10 epochs x 8 minibatches of 256) is ~150 dispatches of
tiny tensors, and each rollout step builds a distribution object and five tensors for 8 rows
(docs/training.md, "The learner"). This module keeps SB3's model, policy, rollout
buffer, callbacks, save and load, and replaces the two hot loops:

* :func:`ppo_update` -- the whole update (every epoch and minibatch, the clipped surrogate, the
  value loss, global-norm gradient clipping, Adam) as one ``jax.jit`` program over
  ``lax.scan``. It reads and writes the torch parameters and the torch Adam state, so a model
  saved after it is an ordinary SB3 model (``PPO.load`` loads it) and a checkpoint resumes
  exactly. The minibatch order is drawn by ``np.random.permutation``, as SB3's RolloutBuffer
  draws it, so from one state the fused update and SB3's ``train()`` take the same steps.
* :class:`FusedLearner` -- a mixin for a :class:`~stable_baselines3.PPO` subclass whose
  ``collect_rollouts`` evaluates the policy with NumPy (~40 us for 8 rows) and
  whose ``train`` calls :func:`ppo_update`. Callbacks see the same ``locals`` they use
  (``infos``, ``dones``, ``new_obs``), so the learning curve, the action log, checkpoints and
  evaluations are the same code as on SB3's path.

The algorithm is SB3's PPO unchanged (per-minibatch advantage normalisation, no value
clipping, ``target_kl`` unused, Adam eps 1e-5); ``learner: sb3`` in a training config runs
SB3's own loops instead. gSDE is SB3's only (its noise matrix is not ported). The Lyapunov
critic's fit (``critic_update``) is compiled the same way; LyapunovPPO dispatches it without
waiting (``critic_update_async``, ``finish``).
"""

from __future__ import annotations

import math
import os
import sys
from functools import cache
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO

from avmc.rl.inference import _layers, mlp_forward, numpy_policy

__all__ = ["FusedLearner", "FusedPPO", "adam_state", "critic_forward", "critic_update",
           "critic_update_async", "deterministic_numpy_policy", "finish", "mlp_forward",
           "numpy_policy", "ppo_update", "set_adam_state", "torch_parameters"]

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _jax():
    """JAX on one CPU thread, with XLA's persistent compilation cache on: a process that
    compiles a program another has compiled (the study's workers, the CLI) loads it (a first
    update of ~3 s instead of 4-7 s). The cache is ``$AVMC_XLA_CACHE`` (empty: off), else
    ``$XDG_CACHE_HOME/avmc/xla`` or ``~/.cache/avmc/xla``."""
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        # one XLA thread, whatever torch has: the update does not run faster on two (the
        # matmuls are 256 rows), and a sum's order must not depend on the thread count, or a
        # run resumed in another process would not continue as it would have (read when JAX
        # starts its CPU backend: a process that ran JAX before keeps its setting)
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + " --xla_cpu_multi_thread_eigen=false"
                                   " intra_op_parallelism_threads=1").strip()
    if "jax" not in sys.modules:
        # importing JAX draws from NumPy's global random stream (10 words, jax 0.10): the
        # stream SB3 seeds and the rollout and the minibatches draw from, so a process that
        # first imports JAX after a checkpoint's restore would go on with another stream
        state = np.random.get_state()  # noqa: NPY002
        import jax

        np.random.set_state(state)  # noqa: NPY002
    import jax

    if not getattr(_jax, "configured", False):
        _jax.configured = True
        folder = os.environ.get("AVMC_XLA_CACHE")
        if folder is None:
            base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"),
                                                                    ".cache")
            folder = os.path.join(base, "avmc", "xla")
        if folder:
            jax.config.update("jax_compilation_cache_dir", folder)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return jax


# ----------------------------------------------------------------------------- parameters
def torch_parameters(module: th.nn.Module) -> dict[str, np.ndarray]:
    """The module's parameters as float32 arrays, by their torch names."""
    return {name: p.detach().cpu().numpy().copy() for name, p in module.named_parameters()}


def deterministic_numpy_policy(policy: Any):
    """``policy.predict(obs, deterministic=True)`` in NumPy (the mean action, clipped to the
    action space; ~20 us a step instead of SB3's ~1 ms) for the policies PPO trains here: an
    ActorCriticPolicy on flat Box observations with Tanh MLPs and a diagonal Gaussian. None for
    any other policy (SB3's predict then serves it). The weights are copied: a later update
    of ``policy`` needs a new call."""
    from gymnasium import spaces
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor

    extractor = getattr(policy, "mlp_extractor", None)
    if not (type(policy).predict is ActorCriticPolicy.predict
            and isinstance(policy, ActorCriticPolicy)
            and isinstance(policy.features_extractor, FlattenExtractor)
            and isinstance(policy.action_dist, DiagGaussianDistribution)
            and not policy.squash_output
            and isinstance(policy.observation_space, spaces.Box)
            and len(policy.observation_space.shape) == 1
            and isinstance(policy.action_space, spaces.Box)
            and type(extractor) is MlpExtractor
            and all(type(m) in (th.nn.Linear, th.nn.Tanh, th.nn.Sequential, MlpExtractor)
                    for m in extractor.modules())
            and any(type(m) is th.nn.Linear for m in extractor.policy_net.modules())
            and any(type(m) is th.nn.Linear for m in extractor.value_net.modules())):
        return None
    forward = numpy_policy(torch_parameters(policy))
    low = policy.action_space.low.astype(np.float32)
    high = policy.action_space.high.astype(np.float32)

    def act(obs: np.ndarray) -> np.ndarray:
        return np.clip(forward(np.asarray(obs, dtype=np.float32))[0], low, high)

    return act


def gaussian_log_prob(actions, mean, log_std, xp=np):
    """log N(actions; mean, exp(log_std)) summed over the action's entries."""
    z = (actions - mean) * xp.exp(-log_std)
    return (-0.5 * z * z - log_std - LOG_SQRT_2PI).sum(-1)


# ----------------------------------------------------------------------------- the update
def _adam_step(params, m, v, t, grads, lr, eps):
    """One step of th.optim.Adam (betas 0.9, 0.999) on parameter trees, as torch computes it:
    p -= lr / (1 - 0.9^t) * m / (sqrt(v) / sqrt(1 - 0.999^t) + eps)."""
    import jax
    import jax.numpy as jnp

    tree_map = jax.tree_util.tree_map
    t = t + 1.0
    m = tree_map(lambda m_, g: 0.9 * m_ + 0.1 * g, m, grads)
    v = tree_map(lambda v_, g: 0.999 * v_ + 0.001 * g * g, v, grads)
    step_size = lr / (1.0 - 0.9 ** t)
    root_bc2 = jnp.sqrt(1.0 - 0.999 ** t)
    params = tree_map(lambda p, m_, v_: p - step_size * m_ / (jnp.sqrt(v_) / root_bc2 + eps),
                      params, m, v)
    return params, m, v, t


@cache
def _compiled_update(batch_size: int, clip_range: float, ent_coef: float, vf_coef: float,
                     max_grad_norm: float, normalize_advantage: bool):
    jax = _jax()
    import jax.numpy as jnp

    def loss_fn(params, obs, actions, old_log_prob, advantages, returns):
        mean, values = mlp_forward(params, obs, jnp)
        log_std = params["log_std"]
        log_prob = gaussian_log_prob(actions, mean, log_std, jnp)
        if normalize_advantage:
            advantages = (advantages - advantages.mean()) / (jnp.std(advantages, ddof=1) + 1e-8)
        ratio = jnp.exp(log_prob - old_log_prob)
        surrogate = jnp.minimum(advantages * ratio,
                                advantages * jnp.clip(ratio, 1 - clip_range, 1 + clip_range))
        policy_loss = -surrogate.mean()
        value_loss = jnp.mean((returns - values) ** 2)
        entropy = (log_std + 0.5 + LOG_SQRT_2PI).sum()
        entropy_loss = -entropy
        loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
        log_ratio = log_prob - old_log_prob
        stats = jnp.stack([policy_loss, value_loss, entropy_loss,
                           jnp.mean((jnp.abs(ratio - 1) > clip_range).astype(jnp.float32)),
                           jnp.mean(jnp.exp(log_ratio) - 1 - log_ratio), loss])
        return loss, stats

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def step(carry, idx, data, lr):
        params, m, v, t = carry
        grads, stats = grad_fn(params, *(x[idx] for x in data))
        # th.nn.utils.clip_grad_norm_ over every parameter
        norm = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree_util.tree_leaves(grads)))
        scale = jnp.minimum(max_grad_norm / (norm + 1e-6), 1.0)
        grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
        return _adam_step(params, m, v, t, grads, lr, 1e-5), stats  # SB3's Adam eps

    @jax.jit
    def update(params, m, v, t, data, order, lr):
        minibatches = order.reshape(-1, batch_size)
        carry, stats = jax.lax.scan(lambda c, idx: step(c, idx, data, lr),
                                    (params, m, v, t), minibatches)
        return (*carry, stats)

    return update


def ppo_update(params: dict, adam: tuple[dict, dict, float], data: tuple, order: np.ndarray,
               learning_rate: float, *, batch_size: int, clip_range: float, ent_coef: float,
               vf_coef: float, max_grad_norm: float, normalize_advantage: bool = True
               ) -> tuple[dict, tuple[dict, dict, float], np.ndarray]:
    """Every epoch and minibatch of a PPO update in one compiled call.

    ``data``: flat (obs, actions, old_log_prob, advantages, returns); ``order``: one
    permutation of the batch per epoch (n_epochs, n); ``adam``: (exp_avg, exp_avg_sq, step).
    Returns the new parameters, Adam state, and per-minibatch statistics (n_minibatches, 6):
    policy loss, value loss, entropy loss, clip fraction, approximate KL, loss.
    """
    update = _compiled_update(batch_size, float(clip_range), float(ent_coef), float(vf_coef),
                              float(max_grad_norm), normalize_advantage)
    m, v, t = adam
    new_params, m, v, t, stats = update(params, m, v, np.float32(t), data,
                                        np.asarray(order, dtype=np.int32),
                                        np.float32(learning_rate))
    return _to_numpy(new_params, m, v, t, stats)


# ----------------------------------------------------------------------------- Lyapunov critic
def critic_forward(params: dict, obs, xp=np):
    """L_phi(o) of :class:`~avmc.rl.lyapunov.LyapunovCritic` (``net.0`` ... ``net.2k``,
    Tanh hidden layers, Softplus output) with NumPy or ``jax.numpy``."""
    layers = _layers(params, "net.")
    h = obs
    for w, b in layers[:-1]:
        h = xp.tanh(h @ w.T + b)
    w, b = layers[-1]
    out = (h @ w.T + b)[..., 0]
    return xp.logaddexp(out, 0.0)  # Softplus


@cache
def _compiled_critic_update(batch_size: int, learned: bool, hinge: bool, pin_weight: float,
                            descent_weight: float):
    jax = _jax()
    import jax.numpy as jnp

    def loss_fn(params, obs, target, goal, now, after, offset):
        # one forward pass over every input of the minibatch: larger matmuls, ~1.5x faster
        parts = [obs, *((goal,) if learned else ()), *((after, now) if hinge else ())]
        values = critic_forward(params, jnp.concatenate(parts), jnp).reshape(len(parts), -1)
        loss = jnp.mean((values[0] - target) ** 2)
        if learned:
            loss = loss + pin_weight * jnp.mean(values[1] ** 2)
        if hinge:
            delta = values[2] - values[3] + offset  # the hinge on eq. 7 (LyapunovPPO)
            loss = loss + descent_weight * jnp.mean(jax.nn.relu(delta))
        return loss

    grad_fn = jax.value_and_grad(loss_fn)

    def step(carry, idx, data, lr):
        params, m, v, t = carry
        i, j = idx
        obs, target, goal, now, after, offset = data
        loss, grads = grad_fn(params, obs[i], target[i], goal[i], now[j], after[j], offset[j])
        return _adam_step(params, m, v, t, grads, lr, 1e-8), loss  # torch's default eps

    @jax.jit
    def update(params, m, v, t, data, order, pairs, lr):
        batches = (order.reshape(-1, batch_size), pairs.reshape(-1, batch_size))
        carry, losses = jax.lax.scan(lambda c, idx: step(c, idx, data, lr),
                                     (params, m, v, t), batches)
        return (*carry, losses)

    return update


def critic_update(params: dict, adam: tuple[dict, dict, float], data: tuple, order: np.ndarray,
                  pairs: np.ndarray, learning_rate: float, *, batch_size: int, learned: bool,
                  hinge: bool, pin_weight: float, descent_weight: float
                  ) -> tuple[dict, tuple[dict, dict, float], np.ndarray]:
    """Every epoch and minibatch of the Lyapunov critic's fit in one compiled call.

    ``data``: (obs, target, goal, now, after, offset), the first three indexed by ``order``
    (n_epochs, n), the pairs by ``pairs`` (n_epochs, n); the hinge is relu(L(after) - L(now)
    + offset), the offset the part of eq. 7's Delta that is not the network's; pad the pairs
    to a fixed length so that a new count of counterexamples does not compile a new program.
    Returns the new parameters, Adam state and the loss of every minibatch.
    """
    return finish(critic_update_async(
        params, adam, data, order, pairs, learning_rate, batch_size=batch_size, learned=learned,
        hinge=hinge, pin_weight=pin_weight, descent_weight=descent_weight))


def critic_update_async(params: dict, adam: tuple[dict, dict, float], data: tuple,
                        order: np.ndarray, pairs: np.ndarray, learning_rate: float, **settings
                        ) -> tuple:
    """:func:`critic_update` dispatched: it returns at once, while XLA computes on its own
    thread; :func:`finish` waits for the result (as NumPy)."""
    update = _compiled_critic_update(
        settings["batch_size"], settings["learned"], settings["hinge"],
        float(settings["pin_weight"]), float(settings["descent_weight"]))
    m, v, t = adam
    return update(params, m, v, np.float32(t), data, np.asarray(order, dtype=np.int32),
                  np.asarray(pairs, dtype=np.int32), np.float32(learning_rate))


def finish(dispatched: tuple) -> tuple[dict, tuple[dict, dict, float], np.ndarray]:
    """(parameters, Adam state, statistics) as NumPy from a dispatched update's outputs."""
    return _to_numpy(*dispatched)


def _to_numpy(params, m, v, t, stats):  # waits for a dispatched computation
    def as_np(tree):
        return {k: np.asarray(x) for k, x in tree.items()}

    return as_np(params), (as_np(m), as_np(v), float(t)), np.asarray(stats)


def adam_state(module: th.nn.Module, optimizer: th.optim.Optimizer
               ) -> tuple[dict, tuple[dict, dict, float]]:
    """A module's parameters and their torch Adam state (zeros before the first step)."""
    params, m, v, t = {}, {}, {}, 0.0
    for name, p in module.named_parameters():
        params[name] = p.detach().numpy().copy()
        state = optimizer.state.get(p, {})
        zeros = np.zeros_like(params[name])
        m[name] = state["exp_avg"].numpy().copy() if "exp_avg" in state else zeros
        v[name] = state["exp_avg_sq"].numpy().copy() if "exp_avg_sq" in state else zeros.copy()
        if "step" in state:
            t = float(state["step"])
    return params, (m, v, t)


def set_adam_state(module: th.nn.Module, optimizer: th.optim.Optimizer, params: dict,
                   adam: tuple[dict, dict, float]) -> None:
    """Write parameters and Adam state back into the torch module and optimiser."""
    m, v, t = adam
    with th.no_grad():
        for name, p in module.named_parameters():
            p.copy_(th.from_numpy(np.array(params[name])))
            state = optimizer.state[p]
            state["step"] = th.tensor(t, dtype=th.float32)
            state["exp_avg"] = th.from_numpy(np.array(m[name]))
            state["exp_avg_sq"] = th.from_numpy(np.array(v[name]))


# ----------------------------------------------------------------------------- the mixin
class FusedLearner:
    """PPO's rollout and update without SB3's per-step and per-minibatch overhead (module
    docstring). Mix in before :class:`~stable_baselines3.PPO`."""

    fused: bool = True  # False: SB3's own collect_rollouts and train

    def _fused_ok(self) -> bool:
        from stable_baselines3.common.distributions import DiagGaussianDistribution

        return (self.fused and not self.use_sde and self.target_kl is None
                and self.clip_range_vf is None
                and isinstance(self.policy.action_dist, DiagGaussianDistribution)
                and type(self.policy.features_extractor).__name__ == "FlattenExtractor"
                and self.policy.share_features_extractor)

    # -- rollout
    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps):
        if not self._fused_ok():
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        params = torch_parameters(self.policy)
        forward = numpy_policy(params)
        log_std = params["log_std"]
        std = np.exp(log_std)
        low, high = self.action_space.low, self.action_space.high
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        buffer = rollout_buffer
        while n_steps < n_rollout_steps:
            obs = np.asarray(self._last_obs, dtype=np.float32)
            mean, values = forward(obs)
            noise = np.random.standard_normal(mean.shape).astype(np.float32)  # noqa: NPY002 - SB3 seeds it
            actions = mean + std * noise
            log_probs = (-0.5 * noise * noise - log_std - LOG_SQRT_2PI).sum(-1)
            clipped_actions = np.clip(actions, low, high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            for idx, done in enumerate(dones):  # bootstrap on time-outs, as SB3 does
                if (done and infos[idx].get("terminal_observation") is not None
                        and infos[idx].get("TimeLimit.truncated", False)):
                    terminal = np.asarray(infos[idx]["terminal_observation"], dtype=np.float32)
                    rewards[idx] += self.gamma * float(forward(terminal[None])[1][0])
            pos = buffer.pos
            buffer.observations[pos] = obs
            buffer.actions[pos] = actions
            buffer.rewards[pos] = rewards
            buffer.episode_starts[pos] = self._last_episode_starts
            buffer.values[pos] = values
            buffer.log_probs[pos] = log_probs
            buffer.pos += 1
            buffer.full = buffer.pos == buffer.buffer_size
            self._last_obs = new_obs
            self._last_episode_starts = dones
        values = th.as_tensor(forward(np.asarray(new_obs, dtype=np.float32))[1])
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # -- update
    def train(self) -> None:
        if not self._fused_ok():
            return super().train()
        from stable_baselines3.common.utils import explained_variance

        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        buffer = self.rollout_buffer
        n = buffer.buffer_size * buffer.n_envs
        # SB3's RolloutBuffer.get: one np.random.permutation per epoch, then minibatches
        order = np.stack([np.random.permutation(n) for _ in range(self.n_epochs)])  # noqa: NPY002
        flat = [buffer.swap_and_flatten(x) for x in
                (buffer.observations, buffer.actions, buffer.log_probs, buffer.advantages,
                 buffer.returns)]
        data = tuple(np.asarray(x, dtype=np.float32).reshape(n, -1) if i < 2 else
                     np.asarray(x, dtype=np.float32).reshape(n) for i, x in enumerate(flat))
        params, adam = adam_state(self.policy, self.policy.optimizer)
        lr = self.policy.optimizer.param_groups[0]["lr"]
        params, adam, stats = ppo_update(
            params, adam, data, order, lr, batch_size=self.batch_size, clip_range=clip_range,
            ent_coef=self.ent_coef, vf_coef=self.vf_coef, max_grad_norm=self.max_grad_norm,
            normalize_advantage=self.normalize_advantage and self.batch_size > 1)
        set_adam_state(self.policy, self.policy.optimizer, params, adam)
        self._n_updates += self.n_epochs
        per_epoch = stats.reshape(self.n_epochs, -1, stats.shape[-1])
        explained_var = explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        self.logger.record("train/entropy_loss", float(stats[:, 2].mean()))
        self.logger.record("train/policy_gradient_loss", float(stats[:, 0].mean()))
        self.logger.record("train/value_loss", float(stats[:, 1].mean()))
        self.logger.record("train/approx_kl", float(per_epoch[-1, :, 4].mean()))  # last epoch
        self.logger.record("train/clip_fraction", float(stats[:, 3].mean()))
        self.logger.record("train/loss", float(stats[-1, 5]))
        self.logger.record("train/explained_variance", explained_var)
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)


class FusedPPO(FusedLearner, PPO):
    """SB3's PPO with the fused rollout and update (a PPO: ``PPO.load`` loads its zip)."""
