"""Deterministic evaluation on held-out scenarios: metrics with CIs and per-step traces."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from avmc.envs.reach import ReachEnv
from avmc.experiments.metrics import EpisodeMetrics, episode_metrics, summarise
from avmc.robot.scenario import Scenario, sample_scenarios

Policy = Callable[[np.ndarray], np.ndarray]  # observation -> action in [-1, 1]^n


@dataclass
class EpisodeTrace:
    """Per-step arrays of one episode (T steps)."""

    time_s: np.ndarray  # (T,)
    error_m: np.ndarray  # (T,) end-effector error after each step
    force_rep_n: np.ndarray  # (T,)
    reward: np.ndarray  # (T,)
    gains: np.ndarray  # (T, n_action) Kp..., Kd..., alpha, beta in SI units
    torque_nm: np.ndarray  # (T, nv)
    unstable: bool
    observations: np.ndarray  # (T + 1, obs_dim) from the reset on (not saved to traces.npz)
    tank_energy_j: np.ndarray | None = None  # (T,) with the passivity filter on
    filter_active: np.ndarray | None = None  # (T,) 1 where the filter changed the gains
    refused_energy_j: np.ndarray | None = None  # (T,)


def run_episode(env: ReachEnv, policy: Policy, scenario: Scenario) -> EpisodeTrace:
    """Play one episode of ``scenario`` with ``policy``; stops early if the env terminates."""
    obs, info = env.reset(options={"scenario": scenario})
    steps = env.config.episode_steps
    error, force, reward = np.full(steps, np.nan), np.zeros(steps), np.zeros(steps)
    gains = np.full((steps, env.gain_box.action_dim), np.nan)
    torque = np.zeros((steps, env.scene.model.nv))
    filtered = env.tank is not None
    tank, active, refused = (np.zeros(steps), np.zeros(steps), np.zeros(steps))
    observations = np.zeros((steps + 1, obs.shape[0]), dtype=obs.dtype)
    observations[0] = obs
    unstable = False
    t = 0
    for t in range(steps):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        observations[t + 1] = obs
        error[t], force[t], reward[t] = info["error_m"], info["force_rep_n"], r
        if env.last_gains is not None:
            g = env.last_gains
            gains[t] = np.concatenate([g.stiffness_n_per_m, g.damping_n_s_per_m, g.coordination])
        torque[t] = env.last_torque_nm
        if filtered and "tank_energy_j" in info:
            tank[t], active[t] = info["tank_energy_j"], info["filter_active"]
            refused[t] = info["filter_refused_j"]
        if terminated or truncated:
            unstable = bool(info.get("unstable") or info.get("invalid_action"))
            break
    n = t + 1
    time_s = env.scene.timestep_s * np.arange(1, n + 1)
    filter_arrays = (tank[:n], active[:n], refused[:n]) if filtered else (None, None, None)
    return EpisodeTrace(time_s, error[:n], force[:n], reward[:n], gains[:n], torque[:n], unstable,
                        observations[: n + 1], *filter_arrays)


def trace_metrics(trace: EpisodeTrace, timestep_s: float) -> EpisodeMetrics:
    return episode_metrics(trace.error_m, trace.force_rep_n, trace.reward, trace.torque_nm,
                           timestep_s, trace.unstable, trace.filter_active,
                           trace.refused_energy_j)


@dataclass
class Evaluation:
    """Metrics of every episode, their summaries and the traces."""

    env_config: dict
    episodes: list[EpisodeMetrics]
    traces: list[EpisodeTrace]
    action_names: list[str]

    @property
    def summary(self) -> dict[str, dict]:
        return summarise(self.episodes)

    def save(self, out_dir: Path, extra: dict | None = None) -> Path:
        """Write ``metrics.json`` (summaries, per-episode metrics) and ``traces.npz``."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        record = {**self.summary, "episodes": [asdict(e) for e in self.episodes],
                  "env_config": self.env_config, **(extra or {})}
        (out_dir / "metrics.json").write_text(json.dumps(record, indent=2, allow_nan=True))
        np.savez_compressed(out_dir / "traces.npz", **stack_traces(self.traces),
                            action_names=np.array(self.action_names))
        return out_dir / "metrics.json"


def stack_traces(traces: list[EpisodeTrace]) -> dict[str, np.ndarray]:
    """Episodes x steps arrays, NaN-padded where an episode ended early."""
    steps = max(t.time_s.size for t in traces)

    def pad(values: np.ndarray) -> np.ndarray:
        out = np.full((steps, *values.shape[1:]), np.nan)
        out[: values.shape[0]] = values
        return out

    fields = ("time_s", "error_m", "force_rep_n", "reward", "gains", "torque_nm")
    stacked = {f: np.stack([pad(getattr(t, f)) for t in traces]) for f in fields}
    stacked["unstable"] = np.array([t.unstable for t in traces])
    if all(t.tank_energy_j is not None for t in traces):
        for f in ("tank_energy_j", "filter_active", "refused_energy_j"):
            stacked[f] = np.stack([pad(getattr(t, f)) for t in traces])
    return stacked


def evaluate(
    policy: Policy | Callable[[ReachEnv], Policy],
    env_config: dict,
    n_episodes: int,
    seed: int,
    *,
    policy_needs_env: bool = False,
) -> Evaluation:
    """Run ``n_episodes`` held-out scenarios (eval stream of ``seed``) with a fixed policy."""
    if n_episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {n_episodes}")
    env = ReachEnv(**env_config)
    act = policy(env) if policy_needs_env else policy
    scenarios = sample_scenarios(n_episodes, seed, "eval", env.distribution)
    traces = [run_episode(env, act, s) for s in scenarios]
    env.close()
    episodes = [trace_metrics(t, env.scene.timestep_s) for t in traces]
    return Evaluation(env.config.model_dump(), episodes, traces, env.gain_box.action_names())


def merge_evaluations(evaluations: list[Evaluation]) -> Evaluation:
    """Pool the episodes of several evaluations (e.g. one policy per training seed)."""
    first = evaluations[0]
    return Evaluation(
        first.env_config,
        [e for ev in evaluations for e in ev.episodes],
        [t for ev in evaluations for t in ev.traces],
        first.action_names,
    )
