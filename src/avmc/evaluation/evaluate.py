"""Deterministic evaluation on held-out scenarios: metrics with CIs and per-step traces."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.evaluation.episode import EpisodeTrace, Policy, run_episode
from avmc.evaluation.metrics import EpisodeMetrics, MetricSummaries, episode_metrics, summarise
from avmc.evaluation.records import write_json
from avmc.robot.scenario import sample_scenarios

__all__ = ["Evaluation", "evaluate", "merge_evaluations", "stack_traces", "trace_metrics"]

PolicyFactory = Callable[[ReachEnv], Policy]  # a policy that needs its env (e.g. its gain box)


def trace_metrics(trace: EpisodeTrace, timestep_s: float) -> EpisodeMetrics:
    return episode_metrics(trace.error_m, trace.force_rep_n, trace.reward, trace.torque_nm,
                           timestep_s, trace.unstable, trace.filter_active,
                           trace.refused_energy_j, trace.reward_terms, trace.segment_starts)


@dataclass
class Evaluation:
    """Metrics of every episode, their summaries and the traces."""

    env: EnvConfig
    episodes: list[EpisodeMetrics]
    traces: list[EpisodeTrace]
    action_names: list[str]

    @property
    def summary(self) -> MetricSummaries:
        return summarise(self.episodes)

    def values(self, name: str) -> list[float]:
        """One metric (an :class:`EpisodeMetrics` field) per episode."""
        return [float(getattr(e, name)) for e in self.episodes]

    def save(self, out_dir: Path, extra: dict | None = None) -> Path:
        """Write ``metrics.json`` (summaries, per-episode metrics) and ``traces.npz``."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        record = {**self.summary.to_dict(), "episodes": [asdict(e) for e in self.episodes],
                  "env_config": self.env.model_dump(mode="json"), **(extra or {})}
        # traces first, atomically: a metrics.json always has its complete traces.npz
        path = out_dir / "traces.npz"
        partial = out_dir / ".traces.npz.partial"
        try:
            with partial.open("wb") as f:
                np.savez_compressed(f, **stack_traces(self.traces),
                                    action_names=np.array(self.action_names))
            os.replace(partial, path)
        except OSError as err:
            partial.unlink(missing_ok=True)
            raise OSError(err.errno, f"cannot write {path}: {err.strerror}", str(path)) from None
        write_json(out_dir / "metrics.json", record)
        return out_dir / "metrics.json"

    TRACE_FIELDS: ClassVar = ("time_s", "error_m", "force_rep_n", "reward", "reward_terms",
                              "gains", "torque_nm")


def stack_traces(traces: list[EpisodeTrace]) -> dict[str, np.ndarray]:
    """Episodes x steps arrays, NaN-padded where an episode ended early."""
    steps = max(t.time_s.size for t in traces)

    def pad(values: np.ndarray) -> np.ndarray:
        out = np.full((steps, *values.shape[1:]), np.nan)
        out[: values.shape[0]] = values
        return out

    stacked = {f: np.stack([pad(getattr(t, f)) for t in traces]) for f in Evaluation.TRACE_FIELDS}
    stacked["unstable"] = np.array([t.unstable for t in traces])
    if all(t.tank_energy_j is not None for t in traces):
        for f in ("tank_energy_j", "filter_active", "refused_energy_j"):
            stacked[f] = np.stack([pad(getattr(t, f)) for t in traces])
    return stacked


def evaluate(
    policy: Policy | PolicyFactory,
    env: EnvConfig | Mapping[str, Any],
    n_episodes: int,
    seed: int,
    *,
    policy_needs_env: bool = False,
) -> Evaluation:
    """Run ``n_episodes`` held-out scenarios (eval stream of ``seed``) with a fixed policy.

    ``env``: the env's settings (a mapping: as read from a file). ``policy_needs_env``:
    ``policy`` is a factory that takes the env and returns the policy.
    """
    if n_episodes < 1:
        raise InputError(f"episodes must be >= 1, got {n_episodes}")
    reach = ReachEnv(config=env) if isinstance(env, EnvConfig) else ReachEnv(**env)
    act = policy(reach) if policy_needs_env else policy
    scenarios = sample_scenarios(n_episodes, seed, "eval", reach.distribution)
    traces = [run_episode(reach, act, s) for s in scenarios]
    reach.close()
    episodes = [trace_metrics(t, reach.step_s) for t in traces]
    return Evaluation(reach.config, episodes, traces, reach.gain_box.action_names())


def merge_evaluations(evaluations: list[Evaluation]) -> Evaluation:
    """Pool the episodes of several evaluations (e.g. one policy per training seed)."""
    first = evaluations[0]
    return Evaluation(
        first.env,
        [e for ev in evaluations for e in ev.episodes],
        [t for ev in evaluations for t in ev.traces],
        first.action_names,
    )
