"""The best constant gains (best-fixed): CMA-ES over the action box, on training scenarios.

The objective is the mean return of one constant action over ``episodes_per_trial`` training
scenarios; the first trial is the hand-tuned gains. Needs the ``tune`` extra (optuna, cmaes).
"""

from __future__ import annotations

import time

import numpy as np

from avmc.control.configuration import NodeConfiguration
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.evaluation.episode import run_episode
from avmc.evaluation.fixed_gains import constant_policy, hand_tuned_action
from avmc.robot.scenario import sample_scenarios

__all__ = ["mean_return", "tune_fixed_gains"]


def mean_return(env: ReachEnv, action: np.ndarray, scenarios) -> float:
    """Mean eq. 9 return of a constant action over ``scenarios``."""
    policy = constant_policy(action)
    return float(np.mean([run_episode(env, policy, s).reward.sum() for s in scenarios]))


def tune_fixed_gains(
    configuration: str, trials: int, seed: int = 0, episodes_per_trial: int = 8,
    env_config: dict | None = None,
) -> dict:
    """Search the action box for the best constant action (CMA-ES via optuna) on training
    scenarios; returns a record with the action, the gains and the search's history."""
    try:
        import optuna
    except ImportError:  # pragma: no cover - an install without the extra
        raise InputError("tuning needs the 'tune' extra: pip install 'avmc[tune]'") from None

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = NodeConfiguration.parse(configuration).name
    env = ReachEnv(**{**(env_config or {}), "configuration": config})
    box = env.gain_box
    scenarios = sample_scenarios(episodes_per_trial, seed, "train", env.distribution)
    names = box.action_names()
    sampler = optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    study = optuna.create_study(direction="maximize", sampler=sampler)
    study.enqueue_trial({n: float(v) for n, v in zip(names, hand_tuned_action(box), strict=True)})
    start = time.perf_counter()

    def objective(trial) -> float:
        action = np.array([trial.suggest_float(n, -1.0, 1.0) for n in names])
        return mean_return(env, action, scenarios)

    study.optimize(objective, n_trials=trials)
    best = np.array([study.best_params[n] for n in names])
    gains = box.to_gains(best)
    values = np.concatenate([gains.stiffness_n_per_m, gains.damping_n_s_per_m,
                             gains.coordination])
    return {
        "configuration": config,
        "env": env.config.model_dump(mode="json"),
        "action": best.tolist(),
        "gains": dict(zip(names, values.tolist(), strict=True)),
        "train_mean_return": study.best_value,
        "trials": trials,
        "episodes_per_trial": episodes_per_trial,
        "seed": seed,
        "sampler": "optuna CmaEsSampler (first trial: hand-tuned gains)",
        "wall_time_s": time.perf_counter() - start,
        "history": [t.value for t in study.trials],
    }
