"""The best constant gains: CMA-ES over the action box, on training scenarios.

The objective is the mean return of one constant action over ``episodes_per_trial`` training
scenarios: the eq. 9 return (best-fixed), or with a Guidance the shaped return R^LLM of eq. 11
(the *shaped optimum*: where the task text moves the best constant gains, searched inside the
Guidance's gain priors). The first trial is the hand-tuned gains, or ``start`` if given (the
search then starts there with a step of 0.3). Needs the ``tune`` extra (optuna, cmaes).
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import needs_extra
from avmc.evaluation.episode import Policy, run_episode
from avmc.evaluation.fixed_gains import constant_policy, hand_tuned_action
from avmc.llm.guidance import Guidance
from avmc.llm.shaping import episode_penalty, prior_action_bounds
from avmc.robot.scenario import sample_scenarios

__all__ = ["mean_return", "progress", "tune_fixed_gains"]

START_STEP = 0.3  # CMA-ES's initial step (action units) when the search starts at ``start``


def mean_return(env: ReachEnv, policy: Policy, scenarios,
                guidance: Guidance | None = None, on_episode=None) -> float:
    """Mean return of ``policy`` over ``scenarios``: eq. 9, or eq. 11 under ``guidance`` (the
    objective of every CMA-ES search here and in experiments/schedules.py). ``on_episode``
    is given each episode's trace (the conditioned start keeps what it needs of them)."""
    returns = []
    for scenario in scenarios:
        trace = run_episode(env, policy, scenario)
        if on_episode is not None:
            on_episode(trace)
        penalty = 0.0 if guidance is None else episode_penalty(trace, guidance,
                                                                env.config.n_nodes)
        returns.append(trace.reward.sum() - penalty)
    return float(np.mean(returns))


def progress(log, trials: int, what: str = "trial"):
    """An optuna callback that logs the best value about ten times over a search (None if
    ``log`` is None)."""
    if log is None:
        return None
    every, started = max(1, trials // 10), time.perf_counter()

    def report(study, trial) -> None:
        done = trial.number + 1
        if done % every == 0 or done == trials:
            log(f"{what} {done}/{trials}: best return {study.best_value:.3f} "
                f"({time.perf_counter() - started:.0f} s)")

    return report


def tune_fixed_gains(
    env: EnvConfig, trials: int, seed: int = 0, episodes_per_trial: int = 8,
    guidance: Guidance | None = None, start: np.ndarray | None = None, log=None,
    on_episode=None, sampler_seed: int | None = None,
) -> dict:
    """Search the action box (within ``guidance``'s gain priors) for the best constant action
    (CMA-ES via optuna) on training scenarios; returns a record with the action, the gains and
    the search's history. ``on_episode(action, trace)``: called for every episode played;
    ``sampler_seed``: CMA-ES's own seed, if not ``seed`` (which draws the scenarios)."""
    try:
        import optuna
    except ImportError as err:  # pragma: no cover - an install without the extra
        raise needs_extra(err) from None

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = env.configuration
    env = ReachEnv(config=env)
    box = env.gain_box
    scenarios = sample_scenarios(episodes_per_trial, seed, "train", env.distribution)
    names = box.action_names()
    low, high = prior_action_bounds(guidance, box)
    first = hand_tuned_action(box) if start is None else np.asarray(start, dtype=float)
    x0 = {n: float(v) for n, v in zip(names, np.clip(first, low, high), strict=True)}
    with warnings.catch_warnings():  # x0/sigma0: deprecated in optuna 4.9, kept until 6
        warnings.simplefilter("ignore", FutureWarning)
        sampler = optuna.samplers.CmaEsSampler(
            x0=x0 if start is not None else None, sigma0=START_STEP if start is not None else None,
            seed=seed if sampler_seed is None else sampler_seed, warn_independent_sampling=False)
    study = optuna.create_study(direction="maximize", sampler=sampler)
    study.enqueue_trial(x0)
    started = time.perf_counter()

    def objective(trial) -> float:
        action = np.array([trial.suggest_float(n, float(lo), float(hi))
                           for n, lo, hi in zip(names, low, high, strict=True)])
        keep = None if on_episode is None else (lambda trace: on_episode(action, trace))
        return mean_return(env, constant_policy(action), scenarios, guidance, keep)

    callback = progress(log, trials)
    study.optimize(objective, n_trials=trials, callbacks=[callback] if callback else None)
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
        "objective": "eq. 9" if guidance is None else "eq. 11 (shaped by the Guidance)",
        "sampler": "optuna CmaEsSampler (first trial: "
                   + ("hand-tuned gains)" if start is None else "the given start)"),
        "wall_time_s": time.perf_counter() - started,
        "history": [t.value for t in study.trials],
    }
