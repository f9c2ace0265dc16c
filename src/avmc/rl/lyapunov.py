"""Lyapunov-constrained PPO (docs/design.md, "RL"; docs/training.md).

The paper publishes no algorithm; this is ours, in the style of PPO-Lagrangian and of Han et al.'s
LAC/SPPO, built on Stable-Baselines3 by subclassing :class:`~stable_baselines3.PPO`:

* cost c_t = |e_E|^2 / s_e^2 + |v_E|^2 / s_v^2 on the task part of the observation (end-effector
  error and velocity; s_e = 0.3 m, s_v = 1 m/s, so c ~ 1 at the start), zero at the goal o*;
* a Lyapunov critic L_phi(o) >= 0 (2 x 128 Tanh MLP, Softplus output) regressed on TD(lambda)
  targets of the discounted cost-to-go, plus a term pinning L(o*) to 0;
* the violation of the descent condition (eq. 7) with the critic frozen during the rollout,
  Delta_t = L(o_{t+1}) - L(o_t) + c c_t (c = 0.1);
* a Lagrange multiplier lambda_L >= 0 raised by dual ascent on mean(Delta) and PPO's advantage
  replaced by (norm(A_R) - lambda_L * norm(A_Delta)) / (1 + lambda_L), A_Delta the
  action-dependent part of Delta (see :func:`violation_advantage`);
* the decrease-satisfaction rate, the fraction of transitions with Delta_t <= 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from torch import nn

from avmc.envs.observation import ObservationLayout

__all__ = ["combine_advantages", "descent_violation", "dual_ascent", "goal_observation",
           "lambda_returns", "LyapunovCritic", "LyapunovPPO", "LyapunovSettings", "standardise",
           "task_cost", "violation_advantage"]


class LyapunovSettings(BaseModel):
    """Hyperparameters of the Lyapunov constraint."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    descent_rate: float = Field(0.1, gt=0, lt=1)  # c in eq. 7
    error_scale_m: float = Field(0.3, gt=0)
    speed_scale_m_s: float = Field(1.0, gt=0)
    critic_learning_rate: float = Field(3e-4, gt=0)
    critic_epochs: int = Field(10, ge=1)
    pin_weight: float = Field(1.0, ge=0)
    multiplier_learning_rate: float = Field(0.05, gt=0)
    multiplier_init: float = Field(0.0, ge=0)
    multiplier_max: float = Field(10.0, gt=0)


# ----------------------------------------------------------------------------- pure pieces
def task_cost(raw_obs: np.ndarray, n_nodes: int, settings: LyapunovSettings) -> np.ndarray:
    """c(o) = |e_E / s_e|^2 + |v_E / s_v|^2 for observations (..., obs_dim)."""
    layout = ObservationLayout(n_nodes)
    ee = layout.end_effector
    e = raw_obs[..., layout.error(ee)] / settings.error_scale_m
    v = raw_obs[..., layout.velocity(ee)] / settings.speed_scale_m_s
    return (e * e).sum(-1) + (v * v).sum(-1)


def goal_observation(raw_obs: np.ndarray, n_nodes: int) -> np.ndarray:
    """o*: the same observations with the end-effector at the target and at rest."""
    layout = ObservationLayout(n_nodes)
    ee = layout.end_effector
    goal = raw_obs.copy()
    goal[..., layout.position(ee)] = raw_obs[..., layout.target]
    goal[..., layout.velocity(ee)] = 0.0
    goal[..., layout.error(ee)] = 0.0
    return goal


def lambda_returns(
    costs: np.ndarray,
    values: np.ndarray,
    last_values: np.ndarray,
    episode_starts: np.ndarray,
    last_episode_starts: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> np.ndarray:
    """TD(lambda) targets of the discounted cost-to-go, arrays (n_steps, n_envs).

    Episodes are cut where a new one starts (the next observation belongs to another episode).
    """
    targets = np.zeros_like(costs)
    last = np.zeros(costs.shape[1])
    n = costs.shape[0]
    for t in reversed(range(n)):
        if t == n - 1:
            not_cut, next_values = 1.0 - last_episode_starts, last_values
        else:
            not_cut, next_values = 1.0 - episode_starts[t + 1], values[t + 1]
        delta = costs[t] + gamma * next_values * not_cut - values[t]
        last = delta + gamma * gae_lambda * not_cut * last
        targets[t] = last + values[t]
    return targets


def descent_violation(
    value_now: np.ndarray, value_next: np.ndarray, cost: np.ndarray, descent_rate: float
) -> np.ndarray:
    """Delta = L(o_{t+1}) - L(o_t) + c * c_t; the descent condition (eq. 7) holds where
    Delta <= 0."""
    return value_next - value_now + descent_rate * cost  # eq. 7


def dual_ascent(multiplier: float, mean_violation: float, settings: LyapunovSettings) -> float:
    """One projected dual-ascent step of lambda_L on the mean violation."""
    step = multiplier + settings.multiplier_learning_rate * mean_violation
    return float(np.clip(step, 0.0, settings.multiplier_max))


def violation_advantage(targets: np.ndarray, values: np.ndarray) -> np.ndarray:
    """A_Delta: the part of Delta_t that the action decides, as a GAE(lambda) estimate.

    With L the cost-to-go, E[L(o_{t+1}) | o_t] = (L(o_t) - c_t) / gamma, so Delta_t minus its
    expectation given o_t is (c_t + gamma L(o_{t+1}) - L(o_t)) / gamma: the TD error of the cost.
    Its GAE(lambda) sum is the lambda-return of the cost minus L (``targets - values``). Subtracting
    the state-dependent part matters: across a batch, Delta varies far more with the state (moving
    vs parked) than with the action, and an un-baselined Delta drowns the reward advantage.
    """
    return targets - values


def standardise(x: np.ndarray) -> np.ndarray:
    """(x - mean) / std over the whole batch."""
    return (x - x.mean()) / (x.std() + 1e-8)


def combine_advantages(
    reward_advantage: np.ndarray, violation_advantage: np.ndarray, multiplier: float
) -> np.ndarray:
    """(norm(A_R) - lambda_L * norm(A_Delta)) / (1 + lambda_L) (docs/training.md).

    Both advantages are standardised first, so that lambda_L alone sets their balance: with
    VecNormalize's reward scaling A_R's spread is far below 1, and a standardised A_Delta next to
    a raw A_R would dominate even for a small multiplier.
    """
    return (standardise(reward_advantage) - multiplier * standardise(violation_advantage)) / (
        1.0 + multiplier
    )


class LyapunovCritic(nn.Module):
    """L_phi(o) >= 0: a 2 x 128 Tanh MLP with a Softplus output."""

    def __init__(self, obs_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.Tanh(),
            nn.Linear(hidden, hidden), nn.Tanh(),
            nn.Linear(hidden, 1), nn.Softplus(),
        )

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.net(obs).squeeze(-1)


# ----------------------------------------------------------------------------- the algorithm
class LyapunovPPO(PPO):
    """PPO whose advantage carries a Lagrangian penalty on Lyapunov descent violations."""

    def __init__(
        self,
        *args: Any,
        n_nodes: int | None = None,
        lyapunov: LyapunovSettings | None = None,
        **kwargs: Any,
    ) -> None:
        self.n_nodes = n_nodes
        self.lyapunov = lyapunov or LyapunovSettings()
        self.multiplier = self.lyapunov.multiplier_init
        self.last_lyapunov_stats: dict[str, float] = {}
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim = int(np.prod(self.observation_space.shape))
        self.lyapunov_critic = LyapunovCritic(obs_dim).to(self.device)
        self.lyapunov_optimizer = th.optim.Adam(
            self.lyapunov_critic.parameters(), lr=self.lyapunov.critic_learning_rate
        )

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "lyapunov_critic", "lyapunov_optimizer"], variables

    # -- observation helpers
    def raw_observations(self, obs: np.ndarray) -> np.ndarray:
        vec_normalize = self.get_vec_normalize_env()
        return vec_normalize.unnormalize_obs(obs) if vec_normalize is not None else obs

    def policy_observations(self, raw_obs: np.ndarray) -> np.ndarray:
        vec_normalize = self.get_vec_normalize_env()
        return vec_normalize.normalize_obs(raw_obs) if vec_normalize is not None else raw_obs

    def lyapunov_values(self, obs: np.ndarray) -> np.ndarray:
        """L_phi of (policy-space) observations (..., obs_dim), as numpy."""
        with th.no_grad():
            tensor = th.as_tensor(obs, dtype=th.float32, device=self.device)
            return self.lyapunov_critic(tensor).cpu().numpy()

    # -- rollout post-processing and training
    def collect_rollouts(self, env, callback, rollout_buffer: RolloutBuffer, n_rollout_steps):
        ok = super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        if ok:
            self._apply_constraint(rollout_buffer)
        return ok

    def _apply_constraint(self, buffer: RolloutBuffer) -> None:
        obs = buffer.observations  # (n, e, obs_dim), policy space
        last_obs = np.asarray(self._last_obs)
        raw = self.raw_observations(obs)
        costs = task_cost(raw, self.n_nodes, self.lyapunov)
        values = self.lyapunov_values(obs)  # the frozen critic of this rollout
        last_values = self.lyapunov_values(last_obs)
        next_values = np.concatenate([values[1:], last_values[None]], axis=0)
        starts = buffer.episode_starts
        last_starts = np.asarray(self._last_episode_starts, dtype=np.float32)
        valid = np.concatenate([starts[1:], last_starts[None]], axis=0) < 0.5
        violation = descent_violation(values, next_values, costs, self.lyapunov.descent_rate)
        mean_violation = float(violation[valid].mean()) if valid.any() else 0.0
        self.multiplier = dual_ascent(self.multiplier, mean_violation, self.lyapunov)
        self._lyapunov_targets = lambda_returns(costs, values, last_values, starts, last_starts,
                                                self.gamma, self.gae_lambda)
        buffer.advantages[:] = combine_advantages(
            buffer.advantages, violation_advantage(self._lyapunov_targets, values),
            self.multiplier)
        self._goal_obs = self.policy_observations(goal_observation(raw, self.n_nodes))
        self.last_lyapunov_stats = {
            "multiplier": self.multiplier,
            "mean_violation": mean_violation,
            "decrease_rate_batch": float(np.mean(violation[valid] <= 0.0)) if valid.any()
            else float("nan"),
            "mean_cost": float(costs.mean()),
        }

    def train(self) -> None:
        super().train()
        loss = self.train_lyapunov_critic()
        for key, value in self.last_lyapunov_stats.items():
            self.logger.record(f"lyapunov/{key}", value)
        self.logger.record("lyapunov/critic_loss", loss)

    def train_lyapunov_critic(self) -> float:
        """Regress L on the TD(lambda) targets and pin L(o*) to 0; returns the last loss."""
        obs = th.as_tensor(self.rollout_buffer.observations.reshape(-1, self._obs_dim),
                           dtype=th.float32, device=self.device)
        goal = th.as_tensor(self._goal_obs.reshape(-1, self._obs_dim), dtype=th.float32,
                            device=self.device)
        target = th.as_tensor(self._lyapunov_targets.reshape(-1), dtype=th.float32,
                              device=self.device)
        n = obs.shape[0]
        generator = th.Generator().manual_seed(int(self.num_timesteps))
        loss_value = float("nan")
        for _ in range(self.lyapunov.critic_epochs):
            order = th.randperm(n, generator=generator)
            for start in range(0, n, self.batch_size):
                idx = order[start : start + self.batch_size]
                fit = th.mean((self.lyapunov_critic(obs[idx]) - target[idx]) ** 2)
                pin = th.mean(self.lyapunov_critic(goal[idx]) ** 2)
                loss = fit + self.lyapunov.pin_weight * pin
                self.lyapunov_optimizer.zero_grad()
                loss.backward()
                self.lyapunov_optimizer.step()
                loss_value = float(loss.item())
        return loss_value

    @property
    def _obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_lyapunov_targets", "_goal_obs"]
