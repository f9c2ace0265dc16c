"""Checks of a Lyapunov certificate: does the descent condition hold for the trained policy?

The condition (eq. 7, ``rl/lyapunov.py``): Delta(o) = L(o') - L(o) + c * cost(o) <= 0, with o' the
observation one control step after o under the policy. We check it

* on fresh deterministic rollouts (held-out scenarios), and
* on states sampled across the workspace: a held-out scenario's target and obstacle, its start
  pose perturbed by up to +-``joint_spread_rad`` per joint (within the joint limits) and random
  joint velocities;

and search for counterexamples: the sampled states with the largest violation, each refined by a
few rounds of random local search (perturbing q and qdot, keeping what raises Delta). Each is
reported with where it is: end-effector position, error, speed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import ReachEnv
from avmc.evaluation.episode import Policy
from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.records import write_json
from avmc.rl.lyapunov import descent_violation
from avmc.robot import panda
from avmc.robot.scenario import sample_scenarios

__all__ = ["CertificateReport", "certify_run", "check_certificate", "Counterexample",
           "sample_state"]

Critic = Callable[[np.ndarray], np.ndarray]  # raw observations (n, d) -> L (n,)
Cost = Callable[[np.ndarray], np.ndarray]  # raw observations (n, d) -> c (n,)


@dataclass(frozen=True)
class Counterexample:
    violation: float  # Delta > 0
    end_effector_m: list[float]
    error_m: float
    speed_m_s: float
    qpos_rad: list[float]
    qvel_rad_s: list[float]
    scenario_index: int


@dataclass(frozen=True)
class CertificateReport:
    decrease_rate_rollouts: float
    decrease_rate_workspace: float
    n_rollout_transitions: int
    n_workspace_states: int
    counterexamples: list[Counterexample]

    def save(self, out_dir: Path) -> Path:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        return write_json(out_dir / "certificate.json", asdict(self))


class _OneStep:
    """Delta of single transitions from chosen states, in one env."""

    def __init__(self, env_config: dict, policy: Policy, critic: Critic, cost: Cost,
                 descent_rate: float, n_scenarios: int, seed: int) -> None:
        self.env = ReachEnv(**env_config)
        self.policy, self.critic, self.cost, self.c = policy, critic, cost, descent_rate
        self.scenarios = sample_scenarios(n_scenarios, seed, "eval", self.env.distribution)
        self.n_nodes = self.env.configuration.n_nodes

    def violation(self, index: int, qpos: np.ndarray, qvel: np.ndarray) -> tuple[float, dict]:
        env = self.env
        env.reset(options={"scenario": self.scenarios[index]})
        obs = env.set_state(qpos, qvel).copy()
        next_obs, *_ = env.step(np.asarray(self.policy(obs), dtype=np.float32))
        pair = np.stack([obs, next_obs]).astype(float)
        values = self.critic(pair)
        delta = float(descent_violation(values[0], values[1], self.cost(pair[:1])[0], self.c))
        layout = ObservationLayout(self.n_nodes)
        ee = layout.end_effector
        where = {"end_effector_m": obs[layout.position(ee)].tolist(),
                 "error_m": float(np.linalg.norm(obs[layout.error(ee)])),
                 "speed_m_s": float(np.linalg.norm(obs[layout.velocity(ee)]))}
        return delta, where


def sample_state(rng: np.random.Generator, start_q: np.ndarray, spread_rad: float,
                 speed_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
    q = np.clip(start_q + rng.uniform(-spread_rad, spread_rad, start_q.size),
                panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD)
    return q, rng.normal(0.0, speed_rad_s, start_q.size)


def check_certificate(
    policy: Policy,
    critic: Critic,
    cost: Cost,
    env_config: dict,
    descent_rate: float,
    *,
    rollout_episodes: int = 10,
    workspace_states: int = 500,
    counterexamples: int = 10,
    refine_rounds: int = 20,
    joint_spread_rad: float = 0.5,
    joint_speed_rad_s: float = 0.5,
    seed: int = 0,
) -> CertificateReport:
    """Decrease-satisfaction rates and the worst counterexamples found (module docstring)."""
    rng = np.random.default_rng(seed)
    # 1. fresh deterministic rollouts
    rollouts = evaluate(policy, env_config, rollout_episodes, seed)
    satisfied = []
    for trace in rollouts.traces:
        obs = trace.observations.astype(float)
        values = critic(obs)
        delta = descent_violation(values[:-1], values[1:], cost(obs[:-1]), descent_rate)
        satisfied.extend((delta <= 0.0).tolist())
    # 2. states across the workspace
    one = _OneStep(env_config, policy, critic, cost, descent_rate, max(workspace_states // 10, 1),
                   seed)
    samples = []
    for _ in range(workspace_states):
        index = int(rng.integers(len(one.scenarios)))
        q, qd = sample_state(rng, np.asarray(one.scenarios[index].start_q_rad), joint_spread_rad,
                             joint_speed_rad_s)
        delta, _ = one.violation(index, q, qd)
        samples.append((delta, index, q, qd))
    rate = float(np.mean([d <= 0.0 for d, *_ in samples]))
    # 3. counterexamples: the worst samples, pushed further by local random search
    found = []
    for delta, index, q, qd in sorted(samples, key=lambda s: -s[0])[:counterexamples]:
        for _ in range(refine_rounds):
            q2 = np.clip(q + rng.uniform(-0.05, 0.05, q.size), panda.JOINT_LOWER_RAD,
                         panda.JOINT_UPPER_RAD)
            qd2 = qd + rng.normal(0.0, 0.1, qd.size)
            d2, _ = one.violation(index, q2, qd2)
            if d2 > delta:
                delta, q, qd = d2, q2, qd2
        if delta > 0.0:
            delta, where = one.violation(index, q, qd)
            found.append(Counterexample(delta, where["end_effector_m"], where["error_m"],
                                        where["speed_m_s"], q.tolist(), qd.tolist(), index))
    return CertificateReport(float(np.mean(satisfied)) if satisfied else float("nan"), rate,
                             len(satisfied), len(samples),
                             sorted(found, key=lambda c: -c.violation))


def certify_run(path: Path, out_dir: Path, episodes: int, states: int, seed: int,
                env_overrides: dict | None = None) -> tuple[CertificateReport, Path, Path]:
    """Check the descent condition of a Lyapunov PPO run (or the first seed of a run folder)
    and save the report; returns (report, its file, the run checked)."""
    from avmc.errors import InputError
    from avmc.rl.lyapunov import LyapunovPPO, task_cost
    from avmc.rl.policy import load_model, load_policy, trained_run_folders

    path = trained_run_folders(Path(path))[0]
    model, vec_normalize, config = load_model(path)
    policy, _ = load_policy(path)
    if not isinstance(model, LyapunovPPO):
        raise InputError(f"{path} has no Lyapunov critic (trained with --algo "
                         f"{config.get('algo', 'ppo')}); certify a lyapunov-ppo run")

    def critic(raw):
        obs = vec_normalize.normalize_obs(raw) if vec_normalize is not None else raw
        return model.lyapunov_values(obs)

    env_config = {**config.get("env", {}), **(env_overrides or {})}
    report = check_certificate(
        policy, critic, lambda raw: task_cost(raw, model.n_nodes, model.lyapunov), env_config,
        model.lyapunov.descent_rate, rollout_episodes=episodes, workspace_states=states,
        seed=seed)
    return report, report.save(Path(out_dir)), path
