"""Scheduled gains: how much can adapting the gains gain at all? References between the best
constant gains and a learned policy.

A gain law maps what the policy observes to an action: each action component is

    a_k = clip(c_k0 + sum_j c_kj s_j, -1, 1)

with features s_j scaled to about [-0.5, 0.5] (the end-effector's distance to the target, its
speed, the time in the episode, the contact force at the hand), computed by envs/loop.py's
``law_action``, so that a law's episodes run compiled (``GainLaw.gain_law``). Laws of growing
richness, each tuned exactly like best-fixed (CMA-ES over the coefficients, the mean eq. 9
return on training scenarios, the first trial at the hand-tuned gains), and evaluated on
held-out scenarios, bound
what state-dependent gains can add over constant ones: if the richest law gains nothing over
``constant``, a learned policy can only match best-fixed, not beat it.

=================  ==============================================  ======================
law                features                                        the policy must see
=================  ==============================================  ======================
constant           none (best-fixed)                               -
distance           |p_tar - p_E| / 0.6 m - 0.5                     eq. 5
distance-speed     + |pdot_E| / 1 m/s - 0.5                        eq. 5
time               t / T - 0.5                                     observe_time
distance-time      distance, time                                  observe_time
contact            distance, |F_hand| / 40 N - 0.5                 observe_contact_force
fragility          log10(the obstacle's cost) / 2                  observe_obstacle_cost
distance-fragility distance, fragility                             observe_obstacle_cost
=================  ==============================================  ======================
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.envs.loop import LAW_FEATURES, feature_offsets, law_action
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError, needs_extra
from avmc.evaluation.fixed_gains import hand_tuned_action
from avmc.experiments.tuning import mean_return, progress
from avmc.robot.scenario import sample_scenarios

__all__ = ["FEATURES", "LAWS", "GainLaw", "headroom", "law_env", "tune_gain_law"]

# feature name -> (what the env must observe, extra env settings)
FEATURES = {
    "distance": {},
    "speed": {},
    "time": {"observe_time": True},
    "contact": {"observe_contact_force": True},
    "fragility": {"observe_obstacle_cost": True},
}
LAWS = {
    "constant": (),
    "distance": ("distance",),
    "distance-speed": ("distance", "speed"),
    "time": ("time",),
    "distance-time": ("distance", "time"),
    "contact": ("distance", "contact"),
    "fragility": ("fragility",),
    "distance-fragility": ("distance", "fragility"),
}


def law_env(law: str, env: EnvConfig | None = None) -> EnvConfig:
    """``env`` with the observations the law's features read."""
    if law not in LAWS:
        raise InputError(f"unknown gain law {law!r}; allowed: {', '.join(LAWS)}")
    settings = (env or EnvConfig()).model_dump()
    for feature in LAWS[law]:
        settings.update(FEATURES[feature])
    return EnvConfig(**settings)


@dataclass(frozen=True)
class GainLaw:
    """A tuned law: ``coefficients`` (n_action, 1 + n_features), the offsets first."""

    law: str
    layout: ObservationLayout
    coefficients: np.ndarray

    @property
    def codes(self) -> np.ndarray:
        """The law's features as envs/loop.py numbers them."""
        return np.array([LAW_FEATURES.index(f) for f in LAWS[self.law]], dtype=np.int64)

    def gain_law(self, layout: ObservationLayout) -> tuple[np.ndarray, np.ndarray]:
        """(coefficients, feature codes): what a compiled episode plays (evaluation/episode.py)."""
        return np.ascontiguousarray(self.coefficients, dtype=float), self.codes

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = np.empty(self.coefficients.shape[0], dtype=np.float32)
        law_action(np.ascontiguousarray(self.coefficients, dtype=float), self.codes,
                   feature_offsets(self.layout), np.asarray(obs), action)
        return action

    def record(self) -> dict:
        return {"law": self.law, "coefficients": self.coefficients.tolist()}


def tune_gain_law(law: str, env: EnvConfig, trials: int, seed: int = 0,
                  episodes_per_trial: int = 8, start: np.ndarray | None = None, log=None
                  ) -> tuple[GainLaw, dict]:
    """CMA-ES over the law's coefficients on training scenarios (as best-fixed is tuned);
    returns the law and a record of the search. ``start``: an action the search starts from
    (offsets; slopes 0), e.g. the tuned constant law's: a richer law then begins where the
    simpler one ended and can only do better on the training scenarios."""
    try:
        import optuna
    except ImportError as err:  # pragma: no cover - an install without the extra
        raise needs_extra(err) from None

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    settings = law_env(law, env)
    env = ReachEnv(config=settings)
    box, layout = env.gain_box, env.layout
    n_features = len(LAWS[law])
    scenarios = sample_scenarios(episodes_per_trial, seed, "train", env.distribution)
    names = box.action_names()
    keys = [f"{n}.{j}" for n in names for j in range(1 + n_features)]
    start_action = hand_tuned_action(box) if start is None else np.asarray(start, dtype=float)
    x0 = {k: (float(start_action[i // (1 + n_features)]) if i % (1 + n_features) == 0 else 0.0)
          for i, k in enumerate(keys)}
    with warnings.catch_warnings():  # x0/sigma0: deprecated in optuna 4.9, kept until 6
        warnings.simplefilter("ignore", FutureWarning)
        sampler = optuna.samplers.CmaEsSampler(
            x0=x0 if start is not None else None, sigma0=0.3 if start is not None else None,
            seed=seed, warn_independent_sampling=False)
    study = optuna.create_study(direction="maximize", sampler=sampler)
    study.enqueue_trial(x0)

    def law_of(params: dict) -> GainLaw:
        c = np.array([params[k] for k in keys]).reshape(len(names), 1 + n_features)
        return GainLaw(law, layout, c)

    def objective(trial) -> float:
        params = {k: trial.suggest_float(k, -1.0 if k.endswith(".0") else -2.0,
                                         1.0 if k.endswith(".0") else 2.0) for k in keys}
        return mean_return(env, law_of(params), scenarios)

    started = time.perf_counter()
    callback = progress(log, trials, f"{law}: trial")
    study.optimize(objective, n_trials=trials, callbacks=[callback] if callback else None)
    best = law_of(study.best_params)
    return best, {"law": law, "env": settings.model_dump(mode="json"),
                  "train_mean_return": study.best_value, "trials": trials,
                  "episodes_per_trial": episodes_per_trial, "seed": seed,
                  "wall_time_s": time.perf_counter() - started, **best.record()}


def headroom(env: EnvConfig, laws: list[str], trials: int, episodes: int, seed: int = 0,
             log=print, episodes_per_trial: int = 8) -> list[dict]:
    """Each law tuned on training scenarios and evaluated on ``episodes`` held-out ones: the
    rows of the headroom table (per-episode returns included, for tests between rows)."""
    from avmc.evaluation.evaluate import evaluate

    rows, start = [], None
    for law in ["constant", *[law for law in laws if law != "constant"]]:
        tuned, record = tune_gain_law(law, env, trials, seed, episodes_per_trial,
                                      start=start, log=log)
        if law == "constant":  # the richer laws start where the constant one ended
            start = tuned.coefficients[:, 0]
            if "constant" not in laws:
                continue
        result = evaluate(tuned, law_env(law, env), episodes, seed)
        s = result.summary
        rows.append({**record, "held_out": s.to_dict(),
                     "returns": result.values("episode_return")})
        log(f"{law}: train return {record['train_mean_return']:.2f}, held-out "
            f"{s.episode_return.text(digits=2)}, final error {s.final_error_m.mean:.3f} m, "
            f"peak F_rep {s.peak_force_n.mean:.1f} N ({record['wall_time_s']:.0f} s)")
    return rows
