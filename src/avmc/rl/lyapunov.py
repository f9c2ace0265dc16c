"""Lyapunov-constrained PPO: eq. 7's descent condition as a constraint on eq. 8's objective
(docs/training.md, "Lyapunov-constrained PPO").

The paper publishes no algorithm; this is ours, in the style of PPO-Lagrangian and of Han et al.'s
LAC/SPPO, built on Stable-Baselines3 by subclassing :class:`~stable_baselines3.PPO`:

* cost c_t = |e_E|^2 / s_e^2 + |v_E|^2 / s_v^2 on the task part of the observation (end-effector
  error and velocity; s_e = 0.3 m, s_v = 1 m/s, so c ~ 1 at the start), zero at the goal o*;
* a Lyapunov critic L_phi(o) >= 0 (2 x 128 Tanh MLP, Softplus output) trained to be a
  Lyapunov function: regressed on TD(lambda) targets of the total (undiscounted, by default)
  cost-to-go outside the ultimate-boundedness ball, a term pinning L(o*) to 0 (off by
  default), and the descent condition itself as a hinge loss on
  the rollout's transitions and on counterexamples that a falsifier finds every few updates by
  stepping sampled workspace states under the policy (Neural Lyapunov Control, Chang et al.
  2019, learns with such a falsifier); at the end of training the certificate fit
  (:meth:`LyapunovPPO.fit_certificate`) fits the candidate L = L_phi + kappa c_B, a known
  term beside the network (c_B the task cost beyond the ball, ``known_cost``; kappa = 50), to
  the trained policy's own closed loop;
* the violation of the descent condition (eq. 7) with the critic frozen during the rollout,
  Delta_t = L(o_{t+1}) - L(o_t) + c c_t (c = 0.1);
* a Lagrange multiplier lambda_L >= 0 raised by dual ascent on mean(Delta) and PPO's advantage
  replaced by (norm(A_R) - lambda_L * norm(A_Delta)) / (1 + lambda_L), A_Delta the
  action-dependent part of Delta (see :func:`violation_advantage`);
* the decrease-satisfaction rate, the fraction of transitions with Delta_t <= 0.

With ``candidate="energy"`` the function asked to decrease is not learned: it is the closed
loop's strict energy V_eps = V + eps dU/dt (``ReachEnv.stored_energy_j``, docs/stability.md),
which falls at every step's own gains whatever the policy does. What the policy can break is
its decrease *along* the trajectory, Delta_t = V_eps(s_{t+1}, g_t) - V_eps(s_t, g_{t-1}): the
energy a gain change injects. The critic then values that injected energy (discounted, PPO's
gamma), its GAE is A_Delta, and lambda_L rises while more than ``energy_violation_budget`` of
the steps inject energy (dual ascent on the rate minus the budget). No falsifier, no hinge: the
certificate is V_eps itself, checked by ``avmc certify``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch as th
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from torch import nn

from avmc.envs.observation import ObservationLayout
from avmc.rl.fused import (
    FusedLearner,
    adam_state,
    critic_update_async,
    finish,
    numpy_policy,
    set_adam_state,
    torch_parameters,
)

__all__ = ["asked_energy_j", "ball_cost", "CertificateNetwork", "combine_advantages",
           "current_settings", "descent_violation", "dual_ascent", "energy_descent",
           "goal_observation", "known_cost", "lambda_returns", "LyapunovCritic", "LyapunovPPO",
           "LyapunovSettings", "outside_ball", "Rollouts", "standardise", "task_cost",
           "violation_advantage"]


PAIR_BLOCK = 4096  # the critic fit's pairs are padded to a multiple of this


class LyapunovSettings(BaseModel):
    """Hyperparameters of the Lyapunov constraint."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    descent_rate: float = Field(0.1, gt=0, lt=1)  # c in eq. 7
    # ultimate boundedness: eq. 7 is asked outside the ball c(o) <= (r / s_e)^2 (at rest: the
    # hand within r of the target), and the critic's cost-to-go charges nothing inside it, so
    # a loop that comes to rest inside the ball owes no decrease there (docs/stability.md)
    ball_radius_m: float = Field(0.03, ge=0, le=0.05)
    # the hinge asks L(o') - L(o) + (c + margin) c(o) <= 0: eq. 7 with room to spare
    descent_margin: float = Field(0.2, ge=0)
    error_scale_m: float = Field(0.3, gt=0)
    speed_scale_m_s: float = Field(1.0, gt=0)
    critic_learning_rate: float = Field(3e-4, gt=0)
    critic_epochs: int = Field(10, ge=1)
    # L(o*) pinned to 0; off by default since the ball's cost-to-go is 0 there already, and
    # the pin dragged L to 0 along the slow approach just outside the ball (docs/stability.md)
    pin_weight: float = Field(0.0, ge=0)
    # L is regressed on the cost-to-go with this discount: 1 (the total future cost) gives
    # L(o') - L(o) = -c(o) along converging trajectories, eq. 7 with margin 1 - c; PPO's 0.99
    # would ask a parked or slow policy for what a discounted sum cannot give
    critic_gamma: float = Field(1.0, gt=0, le=1)
    # the descent condition as a loss on the critic itself: a hinge on Delta over the rollout's
    # transitions and the falsifier's counterexamples (0: the critic is a value only)
    descent_weight: float = Field(1.0, ge=0)
    # counterexample-guided training: every falsify_every updates, falsify_states workspace
    # states are stepped once under the policy; those that violate eq. 7 are kept (up to
    # counterexample_buffer) and trained on (0: off)
    falsify_every: int = Field(2, ge=0)
    falsify_states: int = Field(256, ge=1)
    counterexample_buffer: int = Field(4096, ge=1)
    multiplier_learning_rate: float = Field(0.05, gt=0)
    multiplier_init: float = Field(0.0, ge=0)
    multiplier_max: float = Field(10.0, gt=0)
    # which function must decrease (module docstring): the learned critic (eq. 7) or the
    # closed loop's strict energy along the trajectory; with "energy", the share of steps
    # that may inject energy
    candidate: Literal["learned", "energy"] = "learned"
    energy_violation_budget: float = Field(0.05, ge=0, lt=1)
    # the certificate fit at the end of learn(): the critic fitted to the trained policy's own
    # deterministic closed loop (certificate_episodes rollouts of training scenarios, their
    # realised cost-to-go, and certificate_states workspace states stepped once), then
    # certificate_rounds falsifier rounds each refitted (0 episodes: off)
    certificate_episodes: int = Field(32, ge=0)
    certificate_states: int = Field(2048, ge=1)
    certificate_epochs: int = Field(30, ge=1)
    certificate_rounds: int = Field(2, ge=0)
    # its env steps (rollouts and workspace states) at most this share of the training's
    certificate_share: float = Field(0.1, gt=0, le=1)
    # the hinge's weight in the certificate fit: with the regression's cost-to-go of order 10
    # and eq. 7's per-step decrease of order 0.001, descent_weight's 1 leaves the hinge
    # unheard there (docs/stability.md measures it)
    certificate_descent_weight: float = Field(100.0, ge=0)
    # kappa: the certificate fit's candidate is L(o) = L_phi(o) + kappa c_B(o), c_B the task
    # cost beyond the ball (known_cost): a known descent the network need not learn, that the
    # slow approach near the goal keeps where a network alone flattens; training's constraint
    # uses L_phi alone (measured: with the term the policies ended further off; 0: the network
    # alone throughout; docs/stability.md)
    known_cost_weight: float = Field(50.0, ge=0)
    # the certificate's network reads the system state beside o (ReachEnv.system_state: the
    # obstacles, the torques in flight through the actuation delay, the payload): the next
    # state is a function of both, not of o alone (False: o alone; docs/stability.md)
    certificate_system_state: bool = True
    # the fit's own check: eq. 7 on the transitions of this many more training scenarios
    # (CertificateNetwork.validation_rate; 0: none)
    certificate_validation_episodes: int = Field(8, ge=0)
    # the fit from this many starts (the training critic, then fresh networks), the one that
    # holds eq. 7 on the most validation transitions kept (measured: the training critic's
    # start was kept on each of 5 runs, docs/stability.md)
    certificate_starts: int = Field(1, ge=1)
    # the share of the fit's one-step states (and its falsifier's) drawn near the training
    # rollouts' states outside the ball, their joints perturbed (_workspace_pairs), instead of
    # across the workspace: where held-out rollouts fail (0: all across the workspace;
    # measured in docs/stability.md, not yet the default)
    certificate_near_share: float = Field(0.0, ge=0, le=1)
    # mu: the certified candidate's physical term, mu V_eps(x; pi(o)), the closed loop's strict
    # stored energy at the gains the policy asks at x (asked_energy_j): at held gains it falls
    # wherever the virtual springs pull, near obstacles and in the slow approach, where the
    # network alone fails; the network covers the gain changes that raise it (0: off; per J;
    # measured in docs/stability.md)
    energy_weight_per_j: float = Field(20.0, ge=0)


def current_settings(settings: LyapunovSettings) -> LyapunovSettings:
    """Settings unpickled from the model file of an older avmc lack the newer fields: rebuilt,
    those take their defaults."""
    known = {k: v for k, v in vars(settings).items() if k in LyapunovSettings.model_fields}
    return LyapunovSettings(**known)


# ----------------------------------------------------------------------------- pure pieces
def task_cost(raw_obs: np.ndarray, n_nodes: int, settings: LyapunovSettings) -> np.ndarray:
    """c(o) = |e_E / s_e|^2 + |v_E / s_v|^2 for observations (..., obs_dim)."""
    layout = ObservationLayout(n_nodes)
    ee = layout.end_effector
    e = raw_obs[..., layout.error(ee)] / settings.error_scale_m
    v = raw_obs[..., layout.velocity(ee)] / settings.speed_scale_m_s
    return (e * e).sum(-1) + (v * v).sum(-1)


def asked_energy_j(env, action: np.ndarray) -> float:
    """V_eps(x; g(a)) [J]: the closed loop's strict stored energy (``ReachEnv.stored_energy_j``
    with its cross term, eps = CROSS_TIME_S) now, at the gains the action asks (before any
    safety filter): the certified candidate's physical term, with ``a`` the policy's action
    at x."""
    from avmc.envs.reach import CROSS_TIME_S

    return env.stored_energy_j(env.gain_box.to_gains(action), cross_time_s=CROSS_TIME_S)


def ball_cost(settings: LyapunovSettings) -> float:
    """(r / s_e)^2: the task cost on the ball's surface at rest."""
    return (settings.ball_radius_m / settings.error_scale_m) ** 2


def outside_ball(raw_obs: np.ndarray, n_nodes: int, settings: LyapunovSettings) -> np.ndarray:
    """Whether observations lie outside the ultimate-boundedness ball, c(o) > (r / s_e)^2:
    where eq. 7 is asked."""
    return task_cost(raw_obs, n_nodes, settings) > ball_cost(settings)


def known_cost(raw_obs: np.ndarray, n_nodes: int, settings: LyapunovSettings) -> np.ndarray:
    """c_B(o) = max(c(o) - (r / s_e)^2, 0): the task cost beyond the ball, 0 inside it and
    continuous across its surface."""
    return np.maximum(task_cost(raw_obs, n_nodes, settings) - ball_cost(settings), 0.0)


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


def energy_descent(energies: np.ndarray, last_energies: np.ndarray,
                   episode_starts: np.ndarray) -> np.ndarray:
    """Delta_t = V(s_{t+1}, g_t) - V(s_t, g_{t-1}) from the energies after each step (n, e) and
    those after the step before the rollout (e,); 0 at an episode's first step (its action sets
    the initial system) and where an energy is missing (NaN)."""
    before = np.concatenate([np.asarray(last_energies)[None], energies[:-1]], axis=0)
    delta = energies - before
    delta[np.asarray(episode_starts) > 0.5] = 0.0
    return np.nan_to_num(delta, nan=0.0)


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


@dataclass(frozen=True)
class CertificateNetwork:
    """The certified candidate's network L_psi (``LyapunovPPO.fit_certificate``): a
    :class:`LyapunovCritic` of x = [z(o), (s - system_mean) / system_std], z the policy's
    normalisation of eq. 5's observation and s the system state (``ReachEnv.system_state``;
    empty when the fit reads o alone), standardised with the fit's own states. Weights as
    numpy: saved with the model."""

    weights: dict[str, np.ndarray]
    system_mean: np.ndarray
    system_std: np.ndarray
    # the share of validation transitions (training scenarios the fit did not see) where it
    # meets eq. 7 (NaN: not validated)
    validation_rate: float = math.nan

    @property
    def system_size(self) -> int:
        return int(self.system_mean.size)

    def module(self) -> LyapunovCritic:
        """The network as a torch module."""
        critic = LyapunovCritic(int(self.weights["net.0.weight"].shape[1]))
        critic.load_state_dict({k: th.as_tensor(v) for k, v in self.weights.items()})
        return critic

    @staticmethod
    def widened(critic: LyapunovCritic, states: np.ndarray, obs_dim: int) -> CertificateNetwork:
        """``critic`` (of o alone) with inputs for the system state columns of ``states``
        (raw [o, s] rows), their weights zero: the same function until fitted."""
        weights = {k: v.detach().cpu().numpy().copy() for k, v in critic.state_dict().items()}
        system = np.asarray(states[:, obs_dim:], dtype=float)
        first = weights["net.0.weight"]
        weights["net.0.weight"] = np.hstack(
            [first, np.zeros((first.shape[0], system.shape[1]), first.dtype)])
        std = system.std(axis=0) if len(system) else np.zeros(system.shape[1])
        return CertificateNetwork(weights, system.mean(axis=0) if len(system) else std,
                                  np.where(std > 1e-6, std, 1.0))


@dataclass(frozen=True)
class Rollouts:
    """Raw observations of deterministic rollouts, per step: o, o' (NaN: none), the realised
    cost-to-go of o within its task, the o' its task's cost goes on from after the cut (NaN:
    it ends there) and gamma^k, k the steps from o to that tail."""

    now: np.ndarray
    after: np.ndarray
    to_go: np.ndarray
    tail: np.ndarray
    tail_discount: np.ndarray
    # env snapshots of the steps that start outside the ball (certificate_near_share > 0)
    snapshots: list = field(default_factory=list)
    # whether the rows end in the stored energy V_eps(x; pi(o)) (the candidate's physical
    # term; NaN where unknown: o' of a jump's step)
    energy_column: bool = False

    def targets(self, value: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """The cost-to-go, bootstrapped with ``value`` (the regressed part of L, of raw
        [o, s] rows: the energy column is not handed) at the cut."""
        tail = self.tail[:, :-1] if self.energy_column else self.tail
        known = np.isfinite(tail).all(axis=1)
        boot = np.zeros(len(self.to_go))
        if known.any():
            boot[known] = value(tail[known])
        return self.to_go + self.tail_discount * boot


NEAR_JOINT_RAD = 0.02  # the perturbation of a rollout's state in the certificate fit
NEAR_SPEED_RAD_S = 0.05


# ----------------------------------------------------------------------------- the algorithm
class LyapunovPPO(FusedLearner, PPO):
    """PPO whose advantage carries a Lagrangian penalty on Lyapunov descent violations."""

    def __init__(
        self,
        *args: Any,
        n_nodes: int | None = None,
        lyapunov: LyapunovSettings | None = None,
        env_config: dict | None = None,
        guidance_distribution: dict | None = None,
        **kwargs: Any,
    ) -> None:
        self.n_nodes = n_nodes
        self.lyapunov = lyapunov or LyapunovSettings()
        self.multiplier = self.lyapunov.multiplier_init
        self.last_lyapunov_stats: dict[str, float] = {}
        # the falsifier's env: the training EnvConfig as JSON (saved in the model's zip)
        self.env_config = env_config
        # a conditioned run's GuidanceDistribution as JSON: the falsifier's states read a drawn
        # Guidance, as the training episodes do (llm/conditioning.py)
        self.guidance_distribution = guidance_distribution
        self.counterexamples = np.zeros((0, 2, 0))  # raw (o, o') pairs that violated eq. 7
        self.lyapunov_updates = 0
        self._step_energies: list[list[float]] = []  # energy candidate: V_eps after each step
        self._step_jumps: list[list[bool]] = []  # whether the step moved the target
        self._last_energies: np.ndarray | None = None
        # kappa of the candidate L = L_phi + kappa c_B the critic is fitted as: 0 in training,
        # the settings' known_cost_weight from the certificate fit on (saved with the model;
        # a model file without it had no known term)
        self.known_weight = 0.0
        # mu of its physical term mu V_eps(x; pi(o)): 0 in training, the settings'
        # energy_weight_per_j from the certificate fit on (saved; an older file has none: 0)
        self.energy_weight = 0.0
        # the certified candidate's network (fit_certificate; None: none fitted, the candidate
        # is the training critic's L_phi)
        self.certificate: CertificateNetwork | None = None
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.lyapunov = current_settings(self.lyapunov)
        obs_dim = int(np.prod(self.observation_space.shape))
        self.lyapunov_critic = LyapunovCritic(obs_dim).to(self.device)
        self.lyapunov_optimizer = th.optim.Adam(
            self.lyapunov_critic.parameters(), lr=self.lyapunov.critic_learning_rate,
            fused=True,  # one kernel per step: ~10 % of the critic's update time on a CPU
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
        """The training critic's L_phi(o) of (policy-space) observations (..., obs_dim), as
        numpy: what training's constraint asks to decrease."""
        self._sync_critic()
        with th.no_grad():
            tensor = th.as_tensor(obs, dtype=th.float32, device=self.device)
            return self.lyapunov_critic(tensor).cpu().numpy()

    @property
    def reads_system_state(self) -> bool:
        """Whether the certified candidate reads the system state beside o."""
        return self.certificate is not None and self.certificate.system_size > 0

    @property
    def reads_energy(self) -> bool:
        """Whether the certified candidate has the physical term mu V_eps(x; pi(o)), read as
        the last column of its states."""
        return self.certificate is not None and self.energy_weight > 0

    def certificate_values(self, states: np.ndarray) -> np.ndarray:
        """The certified candidate L = L_psi(x) + kappa c_B(o) + mu V of raw states [o, s, V]
        (..., obs_dim + k + 1: s the system state when :attr:`reads_system_state`, else k = 0;
        V = V_eps(x; pi(o)), ``asked_energy_j``, when :attr:`reads_energy`, else no column;
        another width is a ValueError). With no certificate fitted, L_phi(o) + kappa c_B(o)
        of the first obs_dim columns (a model file of avmc before the certificate network
        had its critic fitted in place, kappa saved)."""
        system = self.certificate.system_size if self.reads_system_state else 0
        width = self._obs_dim + system + int(self.reads_energy)
        if states.shape[-1] != width and (self.certificate is not None
                                          or states.shape[-1] < width):
            raise ValueError(f"the certified candidate reads states of {width} numbers (the "
                             f"policy's observation, the system state"
                             f"{' and the stored energy' if self.reads_energy else ''}), got "
                             f"{states.shape[-1]}")
        value = self._regressed_values(states[..., :self._obs_dim + system])
        if self.reads_energy:
            value = value + self.energy_weight * states[..., -1]
        return value

    def _regressed_values(self, states: np.ndarray) -> np.ndarray:
        """L_psi(x) + kappa c_B(o) of raw [o, s]: the part of the candidate regressed on the
        cost-to-go (the certificate's, or with none fitted the training critic's)."""
        obs = states[..., :self._obs_dim]
        if self.certificate is None:
            return self.lyapunov_values(self.policy_observations(obs)) + self.known_term(obs)
        self._sync_critic()
        module = self._certificate_critic()
        with th.no_grad():
            network = module(th.as_tensor(self.certificate_inputs(states))).numpy()
        return network + self.known_term(obs)

    def certificate_inputs(self, states: np.ndarray) -> np.ndarray:
        """x = [z(o), standardised s] of raw states [o, s] (CertificateNetwork)."""
        d, c = self._obs_dim, self.certificate
        z = self.policy_observations(states[..., :d])
        system = (states[..., d:d + c.system_size] - c.system_mean) / c.system_std
        return np.concatenate([z, system], axis=-1).astype(np.float32)

    def _certificate_critic(self) -> LyapunovCritic:
        """The certificate's torch module and its optimiser, built from its weights once."""
        if getattr(self, "_certificate_module", None) is None:
            self._certificate_module = self.certificate.module()
            self._certificate_optimizer = th.optim.Adam(
                self._certificate_module.parameters(), lr=self.lyapunov.critic_learning_rate)
        return self._certificate_module

    def known_term(self, raw_obs: np.ndarray) -> np.ndarray:
        """kappa c_B(o) of raw observations: the part of L that is not the network."""
        if not self.known_weight:
            return np.zeros(raw_obs.shape[:-1])
        return self.known_weight * known_cost(raw_obs, self.n_nodes, self.lyapunov)

    # -- rollout post-processing and training
    @property
    def energy_candidate(self) -> bool:
        return self.lyapunov.candidate == "energy"

    def collect_rollouts(self, env, callback, rollout_buffer: RolloutBuffer, n_rollout_steps):
        self._step_energies, self._step_jumps = [], []
        ok = super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        if ok:
            if self.energy_candidate:
                self._apply_energy_constraint(rollout_buffer)
            else:
                self._apply_constraint(rollout_buffer)
        return ok

    def _update_info_buffer(self, infos: list[dict], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        # SB3 calls this once per rollout step, after env.step
        self._step_jumps.append([bool(info.get("target_jumped", False)) for info in infos])
        if self.energy_candidate:
            self._step_energies.append([info.get("stored_energy_j", np.nan) for info in infos])

    def _apply_energy_constraint(self, buffer: RolloutBuffer) -> None:
        """The energy candidate's constraint (module docstring)."""
        energies = np.asarray(self._step_energies, dtype=float)  # (n, e)
        if energies.shape != buffer.episode_starts.shape:
            raise RuntimeError("the energy candidate needs info['stored_energy_j'] from every "
                               "step: train with EnvConfig.report_stored_energy")
        last = (self._last_energies if self._last_energies is not None
                else np.full(energies.shape[1], np.nan))
        starts = buffer.episode_starts
        delta = energy_descent(energies, last, starts)
        self._last_energies = energies[-1].copy()
        injected = np.maximum(delta, 0.0)
        obs, last_obs = buffer.observations, np.asarray(self._last_obs)
        self._critic_obs = obs.reshape(-1, obs.shape[-1])  # step-major, as the targets
        self._critic_known = np.zeros(len(self._critic_obs))
        values, last_values = self.lyapunov_values(obs), self.lyapunov_values(last_obs)
        last_starts = np.asarray(self._last_episode_starts, dtype=np.float32)
        self._lyapunov_targets = lambda_returns(injected, values, last_values, starts,
                                                last_starts, self.gamma, self.gae_lambda)
        counted = starts < 0.5  # an episode's first step is not charged
        rate = float(np.mean(delta[counted] > 0.0)) if counted.any() else 0.0
        settings = self.lyapunov
        self.multiplier = dual_ascent(self.multiplier, rate - settings.energy_violation_budget,
                                      settings)
        buffer.advantages[:] = combine_advantages(
            buffer.advantages, violation_advantage(self._lyapunov_targets, values),
            self.multiplier)
        self._transitions = None
        self.last_lyapunov_stats = {
            "multiplier": self.multiplier,
            "mean_violation": float(injected[counted].mean()) if counted.any() else 0.0,
            "decrease_rate_batch": 1.0 - rate,
            "mean_cost": float(injected.mean()),
        }

    def _apply_constraint(self, buffer: RolloutBuffer) -> None:
        obs = buffer.observations  # (n, e, obs_dim), policy space
        self._critic_obs = obs.reshape(-1, obs.shape[-1])  # step-major, as the targets
        last_obs = np.asarray(self._last_obs)
        raw = self.raw_observations(obs)
        costs = task_cost(raw, self.n_nodes, self.lyapunov)
        outside = outside_ball(raw, self.n_nodes, self.lyapunov)
        self._critic_known = None  # training's constraint asks the network alone
        values = self.lyapunov_values(obs)  # the frozen critic of this rollout
        last_values = self.lyapunov_values(last_obs)
        next_values = np.concatenate([values[1:], last_values[None]], axis=0)
        # a target that jumps starts a new task: the cost-to-go is cut there, as at an
        # episode's end, and the step across the jump is not asked to decrease
        jumps = (np.asarray(self._step_jumps, dtype=np.float32).reshape(outside.shape)
                 if np.size(self._step_jumps) == outside.size else np.zeros(outside.shape))
        cut = np.concatenate([buffer.episode_starts[1:], self._last_episode_starts[None]],
                             axis=0).astype(np.float32)
        cut = np.maximum(cut, jumps)
        starts = np.concatenate([buffer.episode_starts[:1], cut[:-1]], axis=0)
        last_starts = cut[-1]
        # eq. 7 is asked of transitions within a task that start outside the ball
        valid = (cut < 0.5) & outside
        violation = descent_violation(values, next_values, costs, self.lyapunov.descent_rate)
        mean_violation = float(violation[valid].mean()) if valid.any() else 0.0
        self.multiplier = dual_ascent(self.multiplier, mean_violation, self.lyapunov)
        self._lyapunov_targets = lambda_returns(costs * outside, values, last_values, starts,
                                                last_starts, self.lyapunov.critic_gamma,
                                                self.gae_lambda)
        next_obs = np.concatenate([obs[1:], last_obs[None]], axis=0)
        # for the descent loss: (o, o', c(o), the part of Delta that is not the network: 0)
        self._transitions = (obs[valid], next_obs[valid], costs[valid],
                             np.zeros(int(valid.sum())))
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
        settings = self.lyapunov
        self.lyapunov_updates += 1
        if settings.falsify_every and self.lyapunov_updates % settings.falsify_every == 0 \
                and self.env_config is not None and not self.energy_candidate:
            found = self.falsify(settings.falsify_states)
            self.logger.record("lyapunov/falsifier_violation_rate", found)
        loss = self.train_lyapunov_critic()  # None: dispatched, logged when it lands
        for key, value in self.last_lyapunov_stats.items():
            self.logger.record(f"lyapunov/{key}", value)
        if loss is not None:
            self.logger.record("lyapunov/critic_loss", loss)
        self.logger.record("lyapunov/counterexamples", len(self.counterexamples))

    def learn(self, *args: Any, **kwargs: Any):
        # a certificate is of the policy it was fitted to: more training drops it (and
        # training's constraint asks the network alone; an older file's critic, fitted in
        # place with the known term, relearns its offset within a few updates)
        self.known_weight, self.certificate, self._certificate_module = 0.0, None, None
        self.energy_weight = 0.0
        model = super().learn(*args, **kwargs)
        if (self.lyapunov.certificate_episodes and self.env_config is not None
                and not self.energy_candidate):
            self.fit_certificate()
        return model

    def _falsifier(self) -> tuple:
        """The falsifier's env and its 32 training scenarios (built once)."""
        from avmc.envs.reach import ReachEnv
        from avmc.robot.scenario import sample_scenarios

        if getattr(self, "_falsifier_env", None) is None:
            self._falsifier_env = ReachEnv(**self.env_config)
            self._falsifier_scenarios = sample_scenarios(32, self.seed or 0, "train",
                                                        self._falsifier_env.distribution)
        return self._falsifier_env, self._falsifier_scenarios

    def fit_certificate(self) -> dict[str, float]:
        """Fit the certified candidate L = L_psi(o, s) + kappa c_B(o) (CertificateNetwork;
        kappa the settings' ``known_cost_weight``, from here on the model's ``known_weight``)
        to the trained deterministic policy's own closed loop: regressed on the cost-to-go
        (outside the ball) of fresh rollouts of training scenarios, bootstrapped where a task
        is cut (``_deterministic_rollouts``), the hinge of eq. 7 (with its margin) on their
        transitions outside the ball and on workspace states stepped once, then
        ``certificate_rounds`` falsifier rounds, each refitted with what it found; then
        checked on the transitions of ``certificate_validation_episodes`` more training
        scenarios (``CertificateNetwork.validation_rate``). With ``certificate_starts`` > 1
        it is fitted from that many starts (the training critic, then fresh networks) and
        the one best on validation is kept. Held-out scenarios are left for ``avmc
        certify``."""
        settings = self.lyapunov
        rng = np.random.default_rng([self.seed or 0, int(self.num_timesteps), 7])
        from avmc.robot.scenario import sample_scenarios

        env, _ = self._falsifier()
        # at most a tenth of the training's env steps (a short test run fits briefly)
        budget = max(int(settings.certificate_share * self.num_timesteps), 1)
        episodes = min(settings.certificate_episodes, max(budget // env.max_episode_steps, 1))
        n_states = min(settings.certificate_states, budget)
        validating = settings.certificate_validation_episodes
        scenarios = sample_scenarios(episodes + validating, self.seed or 0, "train",
                                     env.distribution)
        rollouts = self._deterministic_rollouts(scenarios[:episodes], rng)
        if len(rollouts.now) < self.batch_size:  # not one minibatch: nothing to fit
            return {}
        validation = (self._deterministic_rollouts(scenarios[episodes:], rng) if validating
                      else None)
        ws_now, ws_next = self._one_step_pairs(n_states, rng, rollouts)
        pairs_now = np.concatenate([rollouts.now, ws_now])
        pairs_next = np.concatenate([rollouts.after, ws_next])  # NaN: no o'
        asked = (outside_ball(pairs_now, self.n_nodes, settings)
                 & np.isfinite(pairs_next).all(axis=1))
        self._sync_critic()
        # the first round's bootstrap: the trained network alone, its own candidate
        first_targets = rollouts.targets(
            lambda x: self.lyapunov_values(self.policy_observations(x[:, :self._obs_dim])))
        fits, stats = [], {}
        for start in range(settings.certificate_starts):
            network = self.lyapunov_critic if start == 0 else self._fresh_critic(start)
            states = np.concatenate([rollouts.now, ws_now])
            self.certificate = CertificateNetwork.widened(
                network, states[:, :states.shape[1] - rollouts.energy_column], self._obs_dim)
            self._certificate_module = None
            found = self._fit_rounds(rollouts, first_targets, pairs_now[asked],
                                     pairs_next[asked], n_states, rng)
            self._sync_critic()
            rate = self._validation_rate(validation) if validation is not None else math.nan
            fits.append((rate, start, replace(self.certificate, validation_rate=rate)))
            stats.update({f"certificate/start_{start}_falsifier_violation_rate_{i}": v
                          for i, v in enumerate(found)})
            stats[f"certificate/start_{start}_validation_rate"] = rate
        # the best on validation (the earlier start on a tie; NaN: the only one)
        rate, start, self.certificate = max(fits, key=lambda f: (np.nan_to_num(f[0], nan=-1.0),
                                                                 -f[1]))
        self._certificate_module, self._near = None, []  # (the snapshots: memory)
        stats["certificate/kept_start"] = start
        if getattr(self, "_logger", None) is not None:
            for key, v in stats.items():
                self.logger.record(key, v)
        return stats

    def _fit_rounds(self, rollouts: Rollouts, first_targets: np.ndarray, pairs_now: np.ndarray,
                    pairs_next: np.ndarray, n_states: int, rng: np.random.Generator
                    ) -> list[float]:
        """The certificate fit's rounds from the current :attr:`certificate` (its docstring):
        returns each falsifier round's violation rate."""
        settings, raw_now = self.lyapunov, rollouts.now
        # the regression's states, a whole number of minibatches (the compiled fit's shape)
        keep = np.sort(rng.permutation(len(raw_now))[:len(raw_now) // self.batch_size
                                                      * self.batch_size])
        self._goal_obs = self.certificate_inputs(goal_observation(raw_now[keep], self.n_nodes))
        self._critic_obs = self.certificate_inputs(raw_now[keep])
        self.known_weight = settings.known_cost_weight  # the certified candidate's kappa
        self.energy_weight = settings.energy_weight_per_j  # and mu
        self._critic_known = self.known_term(raw_now[keep])
        found = []
        for round_ in range(settings.certificate_rounds + 1):
            targets = (first_targets if round_ == 0
                       else rollouts.targets(self._regressed_values))
            self._lyapunov_targets = targets[keep]
            self._transitions = (
                self.certificate_inputs(pairs_now), self.certificate_inputs(pairs_next),
                task_cost(pairs_now, self.n_nodes, settings),
                self._known_change(pairs_now, pairs_next))
            self.train_lyapunov_critic(settings.certificate_epochs,
                                       settings.certificate_descent_weight, certificate=True)
            if round_ < settings.certificate_rounds:  # its counterexamples join the hinge
                bad_now, bad_next, rate = self._falsify_certificate(n_states, rng)
                pairs_now = np.concatenate([pairs_now, bad_now])
                pairs_next = np.concatenate([pairs_next, bad_next])
                found.append(rate)
        return found

    def _known_change(self, now: np.ndarray, after: np.ndarray) -> np.ndarray:
        """The change of L's known parts over raw state pairs, kappa (c_B(o') - c_B(o)) + mu
        (V' - V): the part of Delta that is not the network."""
        change = self.known_term(after[:, :self._obs_dim]) - self.known_term(now[:, :self._obs_dim])
        if self.reads_energy:
            change = change + self.energy_weight * (after[:, -1] - now[:, -1])
        return change

    def _validation_rate(self, validation: Rollouts) -> float:
        """The share of validation transitions outside the ball where the certified candidate
        meets eq. 7."""
        settings = self.lyapunov
        asked = (outside_ball(validation.now, self.n_nodes, settings)
                 & np.isfinite(validation.after).all(axis=1))
        if not asked.any():
            return math.nan
        return float(np.mean(self._certificate_delta(validation.now[asked],
                                                     validation.after[asked]) <= 0.0))

    def _certificate_delta(self, now: np.ndarray, after: np.ndarray) -> np.ndarray:
        """Delta of eq. 7 under the certified candidate for raw [o, s] pairs."""
        return descent_violation(self.certificate_values(now), self.certificate_values(after),
                                 task_cost(now, self.n_nodes, self.lyapunov),
                                 self.lyapunov.descent_rate)

    def _fresh_critic(self, start: int) -> LyapunovCritic:
        """A newly initialised critic of o, seeded by the run's seed and ``start`` (torch's
        global generator left as it was)."""
        with th.random.fork_rng():
            th.manual_seed(int(1000 * (self.seed or 0) + start))
            return LyapunovCritic(self._obs_dim)

    def _one_step_pairs(self, n_states: int, rng: np.random.Generator,
                        rollouts: Rollouts | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The fit's states stepped once, raw [o, s]: ``certificate_near_share`` of them near
        the training rollouts' states outside the ball (``rollouts`` sets them for the fit's
        falsifier rounds), the rest across the workspace."""
        if rollouts is not None:
            self._near = rollouts.snapshots
        pool = getattr(self, "_near", [])
        near = int(self.lyapunov.certificate_near_share * n_states) if pool else 0
        far = self._workspace_pairs(n_states - near, rng, system=True)
        if not near:
            return far
        close = self._workspace_pairs(near, rng, system=True, near=pool)
        return np.concatenate([far[0], close[0]]), np.concatenate([far[1], close[1]])

    def _falsify_certificate(self, n_states: int, rng: np.random.Generator
                             ) -> tuple[np.ndarray, np.ndarray, float]:
        """Raw [o, s] pairs of workspace states stepped once that violate eq. 7 outside the
        ball under the certified candidate, and their share."""
        now, after = self._one_step_pairs(n_states, rng)
        bad = ((self._certificate_delta(now, after) > 0.0)
               & outside_ball(now, self.n_nodes, self.lyapunov))
        return now[bad], after[bad], float(bad.mean())

    def _system_state(self, env) -> np.ndarray:
        """The falsifier env's system state, as the certificate reads it (empty: o alone)."""
        return env.system_state() if self.lyapunov.certificate_system_state else np.zeros(0)

    def _deterministic_rollouts(self, scenarios: list, rng: np.random.Generator
                                ) -> Rollouts:
        """Raw states [o, s] and [o', s'] of every step of the deterministic policy's episodes
        on ``scenarios`` (s the system state the certificate reads, ``_system_state``), the
        realised cost-to-go of each o within its task (the ball's cost, ``critic_gamma``),
        the observation its task's cost-to-go goes on from (NaN: none) and that tail's
        discount.

        A task ends at the episode's time limit, where the target jumps, or at an abort. The
        first two are cuts, not ends of the cost (Gymnasium's truncation): the cost-to-go goes
        on from the task's last o' (at a jump, the step's end seen by the old task, the env's
        ``info["observation_before_jump"]``), and the fit bootstraps it with the critic's L
        there (``_bootstrapped``); that step is a transition of the old task, hinged as any.
        """
        env, _ = self._falsifier()
        act = self._deterministic_action()
        features = self._falsifier_features(rng, len(scenarios))
        d = self._obs_dim
        nows, nexts, to_go, tails, discounts = [], [], [], [], []
        snapshots, near = [], self.lyapunov.certificate_near_share > 0
        gamma, energy = self.lyapunov.critic_gamma, self._fit_reads_energy
        for scenario, feature in zip(scenarios, features, strict=True):
            first = np.concatenate([env.reset(options={"scenario": scenario})[0], feature])
            action = act(first)
            obs = self._certificate_row(env, first, action)
            episode, after, cut = [obs], [], []
            terminated = truncated = False
            while not (terminated or truncated):
                if near and outside_ball(obs[None, :d], self.n_nodes, self.lyapunov)[0]:
                    snapshots.append(env.snapshot())
                step, _, terminated, truncated, info = env.step(action)
                step = np.concatenate([step, feature])
                action = act(step)  # the next step's, whose energy is o''s
                obs = self._certificate_row(env, step, None if terminated else action)
                episode.append(obs)
                jumped = bool(info.get("target_jumped", False))
                old = info.get("observation_before_jump")
                # a jump's o' as the old task saw it (its energy, of the old springs: unknown)
                after.append(obs if not jumped else np.full_like(obs, np.nan) if old is None
                             else np.concatenate([old, feature, obs[d:len(obs) - energy],
                                                  [np.nan] * energy]))
                cut.append(jumped)
            raw, after = np.asarray(episode, dtype=float), np.asarray(after, dtype=float)
            cost = task_cost(raw[:-1], self.n_nodes, self.lyapunov)
            cost = cost * outside_ball(raw[:-1], self.n_nodes, self.lyapunov)
            # the realised return (lambda = 1, no critic) within each task
            cut[-1] = True
            ends = np.asarray(cut, dtype=float)
            starts = np.concatenate([[0.0], ends[:-1]])[:, None]
            zeros = np.zeros_like(starts)
            returns = lambda_returns(cost[:, None], zeros, zeros[0], starts, np.ones(1),
                                     gamma, 1.0)[:, 0]
            # each step's task goes on from its last o' (an abort ends the cost: NaN)
            ends_at = np.flatnonzero(ends)
            last = ends_at[np.searchsorted(ends_at, np.arange(len(ends)))]
            tail = after[last]
            if terminated:
                tail[last == len(ends) - 1] = np.nan
            nows.append(raw[:-1])
            nexts.append(after)
            to_go.append(returns)
            tails.append(tail)
            discounts.append(gamma ** (last - np.arange(len(ends)) + 1.0))
        return Rollouts(*(np.concatenate(x) for x in (nows, nexts, to_go, tails, discounts)),
                        snapshots=snapshots, energy_column=energy)

    @property
    def _fit_reads_energy(self) -> bool:
        """Whether the certificate fit's states end in the stored energy (mu > 0)."""
        return self.lyapunov.energy_weight_per_j > 0

    def _deterministic_action(self) -> Callable[[np.ndarray], np.ndarray]:
        """The deterministic policy's action of a raw observation (float32, in the box)."""
        low, high = self.action_space.low, self.action_space.high
        mean_action = numpy_policy(torch_parameters(self.policy))

        def act(obs: np.ndarray) -> np.ndarray:
            policy_obs = self.policy_observations(obs).astype(np.float32)[None]
            return np.clip(mean_action(policy_obs)[0][0], low, high).astype(np.float32)

        return act

    def _certificate_row(self, env, obs: np.ndarray, action: np.ndarray | None) -> np.ndarray:
        """The raw state [o, s, V] the certificate reads now (o with its Guidance features;
        s ``_system_state``; V = V_eps(x; a) of the policy's ``action`` here, only with
        mu > 0: NaN without an action, after an abort)."""
        parts = [obs, self._system_state(env)]
        if self._fit_reads_energy:
            parts.append([math.nan if action is None else asked_energy_j(env, action)])
        return np.concatenate(parts)

    def _workspace_pairs(self, n_states: int, rng: np.random.Generator, system: bool = False,
                         near: list | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Raw (o, o') of ``n_states`` workspace states stepped once under the deterministic
        policy (training scenarios, ``sample_workspace_state``); with ``system``, the states
        [o, s] the certificate reads (``_system_state``). With ``near`` (env snapshots), the
        states are drawn from them instead, joints perturbed by N(0, NEAR_JOINT_RAD) and
        speeds by N(0, NEAR_SPEED_RAD_S): the neighbourhood of where the loop went."""
        from avmc.robot import panda
        from avmc.robot.scenario import sample_workspace_state

        env, scenarios = self._falsifier()
        starts = []
        for _ in range(n_states):
            if near:  # a snapshot and the perturbation of its joint state
                snapshot = near[int(rng.integers(len(near)))]
                starts.append((snapshot, rng.normal(0.0, NEAR_JOINT_RAD, env.scene.model.nq),
                               rng.normal(0.0, NEAR_SPEED_RAD_S, env.scene.model.nv)))
                continue
            scenario = scenarios[int(rng.integers(len(scenarios)))]
            q, qd = sample_workspace_state(rng, np.asarray(scenario.start_q_rad))
            starts.append((scenario, q, qd))
        # one reset per state: its deterministic action from its own observation, then the step
        act = self._deterministic_action()
        d = self._obs_dim
        now, after = [], []
        features = self._falsifier_features(rng, n_states)
        for i, (start, q, qd) in enumerate(starts):
            if near:
                env.restore(start)
                data = env.scene.data
                q = np.clip(data.qpos + q, panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD)
                qd = data.qvel + qd
            else:
                env.reset(options={"scenario": start})
            obs = np.concatenate([env.set_state(q, qd), features[i]])
            action = act(obs)
            now.append(self._certificate_row(env, obs, action) if system else obs)
            step, _, terminated, _, _ = env.step(action)
            obs = np.concatenate([step, features[i]])
            ahead = act(obs) if system and self._fit_reads_energy and not terminated else None
            after.append(self._certificate_row(env, obs, ahead) if system else obs)
        width = len(now[0]) if now else d + (self._system_state(env).size
                                             + self._fit_reads_energy if system else 0)
        return (np.asarray(now, dtype=float).reshape(-1, width),
                np.asarray(after, dtype=float).reshape(-1, width))

    def falsify(self, n_states: int, rng: np.random.Generator | None = None,
                keep: bool = True) -> float:
        """Step ``n_states`` workspace states once under the deterministic policy; keep those
        that violate eq. 7 outside the ball under the current critic as counterexamples
        (unless ``keep`` is False); returns their share."""
        self._falsify_calls = getattr(self, "_falsify_calls", 0) + 1
        rng = rng or np.random.default_rng([self.seed or 0, int(self.num_timesteps),
                                            self._falsify_calls])
        raw_now, raw_next = self._workspace_pairs(n_states, rng)
        cost = task_cost(raw_now, self.n_nodes, self.lyapunov)
        delta = descent_violation(
            self.lyapunov_values(self.policy_observations(raw_now)),
            self.lyapunov_values(self.policy_observations(raw_next)),
            cost, self.lyapunov.descent_rate)
        bad = (delta > 0.0) & outside_ball(raw_now, self.n_nodes, self.lyapunov)
        if not keep:
            return float(bad.mean())
        pairs = np.stack([raw_now[bad], raw_next[bad]], axis=1)
        kept = (np.concatenate([self.counterexamples, pairs]) if len(self.counterexamples)
                else pairs)
        self.counterexamples = kept[-self.lyapunov.counterexample_buffer:]
        return float(bad.mean())

    def _falsifier_features(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, k): the Guidance features each falsifier state reads (k = 0 unconditioned)."""
        if self.guidance_distribution is None:
            return np.zeros((n, 0))
        from avmc.llm.conditioning import GuidanceDistribution, guidance_features

        distribution = GuidanceDistribution(**self.guidance_distribution)
        return np.stack([guidance_features(distribution.sample(rng)) for _ in range(n)])

    def train_lyapunov_critic(self, epochs: int | None = None,
                              descent_weight: float | None = None, certificate: bool = False
                              ) -> float | None:
        """Fit L to its targets (TD(lambda); the cost-to-go, ``critic_gamma``, or with the
        energy candidate the injected energy); for the learned candidate also pin L(o*) to 0
        and hinge the descent condition over the rollout's transitions and the
        counterexamples; returns the last loss (None with the fused learner: the fit is
        dispatched and its loss logged when the critic is next read). With ``certificate``
        the network fitted is the certificate's, on its inputs (training's counterexamples,
        states without s, left out).

        The observations are the rollout's in step-major order, the order of the targets
        (SB3's ``RolloutBuffer.get`` flattens the buffer env-major during PPO's update; until
        a fix, CHANGELOG.md, the critic was regressed on the targets of other steps).
        """
        self._sync_critic()  # a fit still in flight is the start of this one
        settings = self.lyapunov
        obs = np.asarray(self._critic_obs, dtype=np.float32)
        critic = ((self._certificate_critic(), self._certificate_optimizer) if certificate
                  else (self.lyapunov_critic, self.lyapunov_optimizer))
        # the network's targets: L's less the known term
        known = getattr(self, "_critic_known", None)
        target = (np.asarray(self._lyapunov_targets).reshape(-1)
                  - (0.0 if known is None else known)).astype(np.float32)
        learned = not self.energy_candidate  # the energy candidate's critic is a value only
        goal = now = after = offset = None
        if learned:
            goal = np.asarray(self._goal_obs, dtype=np.float32).reshape(-1, obs.shape[1])
            now, after, cost, known_step = self._transitions
            # training's counterexamples: raw pairs, normalised with today's statistics
            if len(self.counterexamples) and not certificate:
                extra = self.counterexamples
                now = np.concatenate([now, self.policy_observations(extra[:, 0])])
                after = np.concatenate([after, self.policy_observations(extra[:, 1])])
                cost = np.concatenate([cost, task_cost(extra[:, 0], self.n_nodes, settings)])
                known_step = np.concatenate([known_step, self.known_term(extra[:, 1])
                                             - self.known_term(extra[:, 0])])
            # the hinge's Delta = L_phi(o') - L_phi(o) + offset: eq. 7 with its margin
            offset = ((settings.descent_rate + settings.descent_margin) * cost
                      + known_step).astype(np.float32)
        n, m = obs.shape[0], len(now) if learned else 0
        generator = th.Generator().manual_seed(int(self.num_timesteps))
        orders, pairs = [], []
        for _ in range(epochs or settings.critic_epochs):
            orders.append(th.randperm(n, generator=generator))
            if learned:
                pairs.append(th.randint(0, max(m, 1), (n,), generator=generator))
        weight = settings.descent_weight if descent_weight is None else descent_weight
        hinge = learned and weight > 0 and m > 0
        fit = self._fit_critic_fused if self._fused_ok() else self._fit_critic_torch
        return fit(critic, obs, target, goal, now, after, offset, orders, pairs, learned, hinge,
                   weight)

    def _fit_critic_fused(self, critic, obs, target, goal, now, after, offset, orders, pairs,
                          learned, hinge, weight) -> float:
        settings, d = self.lyapunov, obs.shape[1]
        n = len(obs)
        # the pairs padded to a fixed length: one compiled program whatever their number
        # (more pairs than that in the certificate fit: rounded up, few programs)
        capacity = max(n + settings.counterexample_buffer,
                       -(-len(now) // PAIR_BLOCK) * PAIR_BLOCK if hinge else 0)
        padded = [np.zeros((capacity, d), np.float32), np.zeros((capacity, d), np.float32),
                  np.zeros(capacity, np.float32)]
        if hinge:
            m = len(now)
            for out, x in zip(padded, (now, after, offset), strict=True):
                out[:m] = x
        data = (obs, target, goal if learned else obs, *padded)
        order = th.stack(orders).numpy()
        pair_index = th.stack(pairs).numpy() if learned else np.zeros_like(order)
        params, adam = adam_state(*critic)
        # dispatched, not awaited: XLA fits the critic on the second core while the next
        # rollout steps the envs; the first reader of the critic waits (_sync_critic)
        self._pending_critic = critic, critic_update_async(
            params, adam, data, order, pair_index, settings.critic_learning_rate,
            batch_size=self.batch_size, learned=learned, hinge=hinge,
            pin_weight=settings.pin_weight, descent_weight=weight)
        return None

    def _sync_critic(self) -> None:
        """Write a dispatched critic fit into the torch critic (waiting for it) and log its
        last loss; every reader of the critic calls this first."""
        pending = self.__dict__.pop("_pending_critic", None)
        if pending is None:
            return
        (module, optimizer), pending = pending
        params, adam, losses = finish(pending)
        set_adam_state(module, optimizer, params, adam)
        if module is getattr(self, "_certificate_module", None):
            self._store_certificate()
        self.last_critic_loss = float(losses[-1])
        if getattr(self, "_logger", None) is not None:
            self.logger.record("lyapunov/critic_loss", self.last_critic_loss)

    def save(self, *args: Any, **kwargs: Any) -> None:
        self._sync_critic()
        super().save(*args, **kwargs)

    def _fit_critic_torch(self, critic, obs, target, goal, now, after, offset, orders, pairs,
                          learned, hinge, weight) -> float:
        settings, (module, optimizer) = self.lyapunov, critic

        def tensor(x):
            return th.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

        obs, target = tensor(obs), tensor(target)
        if learned:
            goal, now, after, offset = tensor(goal), tensor(now), tensor(after), tensor(offset)
        n = obs.shape[0]
        loss_value = float("nan")
        for epoch, order in enumerate(orders):
            for start in range(0, n, self.batch_size):
                idx = order[start : start + self.batch_size]
                # one forward pass over every input of the minibatch (o, o*, and the pairs)
                parts = [obs[idx]]
                if learned:
                    j = pairs[epoch][start : start + self.batch_size]
                    parts += [goal[idx], *((after[j], now[j]) if hinge else ())]
                values = th.split(module(th.cat(parts)), [len(x) for x in parts])
                loss = th.mean((values[0] - target[idx]) ** 2)
                if learned:
                    loss = loss + settings.pin_weight * th.mean(values[1] ** 2)
                if hinge:
                    delta = values[2] - values[3] + offset[j]
                    loss = loss + weight * th.mean(th.relu(delta))
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                loss_value = float(loss.item())
        if module is getattr(self, "_certificate_module", None):
            self._store_certificate()
        return loss_value

    def _store_certificate(self) -> None:
        """The certificate module's weights into :attr:`certificate` (what is saved)."""
        weights = {k: v.detach().cpu().numpy().copy()
                   for k, v in self._certificate_module.state_dict().items()}
        self.certificate = replace(self.certificate, weights=weights)

    @property
    def _obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_lyapunov_targets", "_goal_obs",
                "_critic_obs", "_critic_known", "_pending_critic", "_transitions", "_falsifier_env",
                "_certificate_module", "_certificate_optimizer", "_near",
                "_falsifier_scenarios",
                "_step_energies"]
