"""Fixed-gain controllers: the hand-tuned baseline and the best constant action (best-fixed).

Hand-tuned gains (every configuration): Kp = 300 N/m and Kd = 40 N s/m at every node, alpha = 0.3,
beta = 0.5. Chosen by hand, not searched: an end-effector spring stiff enough to reach the
0.12 m success radius in a few tenths of a second, with damping ratio ~0.7 for the ~3 kg
effective mass of the arm at the hand (Kd = 2 * 0.7 * sqrt(300 * 3)); alpha = 0.3 leaves most
authority with the end-effector while links 4 and 6 shape the posture, and beta = 0.5 splits that
share evenly, the neutral choice.

Best-fixed: the constant action that maximises the mean return on training scenarios, found with
optuna's CMA-ES sampler over the same action box the policy uses (``avmc tune-baseline``).
The values shipped in ``assets/best_fixed.json`` were produced by the command recorded there.
"""

from __future__ import annotations

import json
import time
from importlib import resources
from pathlib import Path

import numpy as np

from avmc.control.configuration import NodeConfiguration
from avmc.control.gains import GainBox
from avmc.envs.reach import ReachEnv
from avmc.experiments.evaluate import Policy, run_episode
from avmc.robot.scenario import sample_scenarios

HAND_TUNED_STIFFNESS_N_PER_M = 300.0
HAND_TUNED_DAMPING_N_S_PER_M = 40.0
HAND_TUNED_COORDINATION = (0.3, 0.5)


def constant_policy(action: np.ndarray) -> Policy:
    """A policy that always outputs ``action``."""
    fixed = np.asarray(action, dtype=np.float32).copy()
    return lambda obs: fixed


def hand_tuned_action(box: GainBox) -> np.ndarray:
    """The hand-tuned gains of the module docstring as an action of ``box``."""
    k, c = box.configuration.n_nodes, box.configuration.n_coordination
    values = np.array([HAND_TUNED_STIFFNESS_N_PER_M] * k + [HAND_TUNED_DAMPING_N_S_PER_M] * k
                      + list(HAND_TUNED_COORDINATION[:c]))
    return box.to_action(box.split(values))


def load_fixed_action(path: Path | None, configuration: str) -> dict:
    """A fixed-gain record {"configuration", "action" and/or "gains", ...} from a JSON file.

    ``path`` may be a file written by ``avmc tune-baseline``, a hand-written file with
    "configuration" and "gains" (SI units, names as ``GainBox.action_names``), or None for the
    shipped best-fixed values.
    """
    if path is None:
        records = json.loads(
            resources.files("avmc.assets").joinpath("best_fixed.json").read_text()
        )
        if configuration not in records:
            raise ValueError(f"no shipped best-fixed gains for {configuration!r}; run "
                             f"'avmc tune-baseline --config {configuration}'")
        return records[configuration]
    record = json.loads(Path(path).read_text())
    if not isinstance(record, dict) or "configuration" not in record or not (
        "action" in record or "gains" in record
    ):
        raise ValueError(f"{path} is not a fixed-gain file (needs 'configuration' and "
                         f"'action' or 'gains')")
    if record["configuration"] != configuration:
        raise ValueError(f"{path} holds gains for {record['configuration']!r}, "
                         f"not for {configuration!r}")
    return record


def mean_return(env: ReachEnv, action: np.ndarray, scenarios) -> float:
    policy = constant_policy(action)
    return float(np.mean([run_episode(env, policy, s).reward.sum() for s in scenarios]))


def tune_fixed_gains(
    configuration: str, trials: int, seed: int = 0, episodes_per_trial: int = 8
) -> dict:
    """Search the action box for the best constant action (CMA-ES via optuna) on training
    scenarios; returns a record with the action, the gains and the search's history."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = NodeConfiguration.parse(configuration).name
    env = ReachEnv(configuration=config)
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
