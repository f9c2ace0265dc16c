"""Fixed-gain controllers: the hand-tuned baseline, the shipped best constant gains, gain files.

Hand-tuned gains (every configuration): Kp = 300 N/m and Kd = 40 N s/m at every node, alpha = 0.3,
beta = 0.5. Chosen by hand, not searched: an end-effector spring stiff enough to reach the
0.12 m success radius in a few tenths of a second, with damping ratio ~0.7 for the ~3 kg
effective mass of the arm at the hand (Kd = 2 * 0.7 * sqrt(300 * 3)); alpha = 0.3 leaves most
authority with the end-effector while links 4 and 6 shape the posture, and beta = 0.5 splits that
share evenly, the neutral choice.

Best-fixed: the constant action that maximises the mean return on training scenarios, found with
CMA-ES over the same action box the policy uses (``avmc tune-baseline``,
:mod:`avmc.experiments.tuning`); the values shipped in ``assets/best_fixed.json`` were produced
by the command recorded there.

A gain file is JSON with ``"configuration"`` and either ``"gains"`` (SI units, named as
:meth:`~avmc.control.gains.GainBox.action_names`, e.g. ``{"Kp_E": 300, "Kd_E": 40}``) or
``"action"`` (numbers in [-1, 1], in the action layout).
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path

import numpy as np

from avmc.control.gains import GainBox
from avmc.envs.reach import EnvConfig, ReachEnv
from avmc.envs.readings import DEFAULT_READING
from avmc.errors import InputError
from avmc.evaluation.episode import Policy
from avmc.evaluation.records import read_json

__all__ = [
    "ConstantPolicy",
    "FIXED_CONTROLLERS",
    "constant_policy",
    "fixed_gain_action",
    "fixed_gain_factory",
    "gain_file_configuration",
    "hand_tuned_action",
    "load_fixed_gains",
    "shipped_best_fixed_digest",
]

FIXED_CONTROLLERS = ("hand-tuned", "best-fixed")
HAND_TUNED_STIFFNESS_N_PER_M = 300.0
HAND_TUNED_DAMPING_N_S_PER_M = 40.0
HAND_TUNED_COORDINATION = (0.3, 0.5)
BEST_FIXED_FILE = "best_fixed.json"


class ConstantPolicy:
    """A policy that always outputs one action (float32): the gain law with no features, so
    its episodes run compiled (evaluation/episode.py)."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = np.asarray(action, dtype=np.float32).copy()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.action

    def gain_law(self, layout) -> tuple[np.ndarray, np.ndarray]:
        """(coefficients (n, 1): the action, feature codes: none), as envs/loop.py reads."""
        return self.action.astype(float)[:, None], np.zeros(0, dtype=np.int64)


def constant_policy(action: np.ndarray) -> Policy:
    """A policy that always outputs ``action``."""
    return ConstantPolicy(action)


def hand_tuned_action(box: GainBox) -> np.ndarray:
    """The hand-tuned gains of the module docstring as an action of ``box``."""
    k, c = box.configuration.n_nodes, box.configuration.n_coordination
    values = np.array([HAND_TUNED_STIFFNESS_N_PER_M] * k + [HAND_TUNED_DAMPING_N_S_PER_M] * k
                      + list(HAND_TUNED_COORDINATION[:c]))
    return box.to_action(box.split(values))


def _shipped_text() -> str:
    return resources.files("avmc.assets").joinpath(BEST_FIXED_FILE).read_text()


def shipped_best_fixed_digest(reading: str, configuration: str) -> str:
    """SHA-256 of the shipped best-fixed gains of one reading and configuration (part of a
    study job's identity)."""
    import json

    record = json.loads(_shipped_text()).get(reading, {}).get(configuration)
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def load_fixed_gains(path: Path | None, configuration: str, reading: str = DEFAULT_READING
                     ) -> dict:
    """A fixed-gain record {"configuration", "action" and/or "gains", ...}.

    ``path``: a file written by ``avmc tune-baseline``, a hand-written gain file, or None for the
    shipped best-fixed gains of ``configuration`` under ``reading`` (each reading has its own:
    they are the best constant gains of that reading's reward and physics).
    """
    import json

    if path is None:
        records = json.loads(_shipped_text())
        record = records.get(reading, {}).get(configuration)
        if record is None:
            raise InputError(f"no shipped best-fixed gains for {configuration} under the "
                             f"reading {reading!r}; run 'avmc tune-baseline --reading {reading} "
                             f"--nodes {configuration}' and pass its file as --controller")
        return record
    record = read_json(Path(path), "gain file")
    if not isinstance(record, dict) or "configuration" not in record or not (
        "action" in record or "gains" in record
    ):
        raise InputError(f"{path} is not a fixed-gain file (needs 'configuration' and "
                         f"'action' or 'gains')")
    if record["configuration"] != configuration:
        raise InputError(f"{path} holds gains for {record['configuration']!r}, "
                         f"not for {configuration!r}")
    return record


def gain_file_configuration(path: Path) -> str | None:
    """The node configuration a gain file says it holds gains for (None if it names none: it
    is then refused, naming what it lacks, when it is loaded)."""
    record = read_json(Path(path), "gain file")
    configuration = record.get("configuration") if isinstance(record, dict) else None
    return configuration if isinstance(configuration, str) else None


def fixed_gain_action(record: dict, box: GainBox, name: str = "gain file") -> np.ndarray:
    """The action of a fixed-gain record in ``box``; InputError says what is wrong.

    Gains in SI units do not depend on the action scale and are preferred; an "action" alone is
    taken as it is.
    """
    names = box.action_names()
    if record.get("gains") is not None:
        gains = record["gains"]
        if not isinstance(gains, dict) or set(gains) != set(names):
            raise InputError(f"{name}: gains must give exactly {', '.join(names)}")
        for key in names:  # a number each (or its text): not null, not true/false
            if isinstance(gains[key], bool) or not isinstance(gains[key], int | float | str):
                raise InputError(f"{name}: gain {key} must be a number, got "
                                 f"{json.dumps(gains[key])}")
        try:
            values = np.array([float(gains[n]) for n in names])
            return box.to_action(box.split(values))
        except (TypeError, ValueError) as err:
            raise InputError(f"{name}: {err}") from None
    action = record.get("action")
    if isinstance(action, list) and any(isinstance(a, bool) for a in action):
        raise InputError(f"{name}: action must be {box.action_dim} numbers, not true/false")
    try:
        action = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: action must be {box.action_dim} finite numbers, "
                         f"got {action!r}") from None
    if action.shape != (box.action_dim,) or not np.all(np.isfinite(action)):
        raise InputError(f"{name}: action must be {box.action_dim} finite numbers for "
                         f"{box.configuration.name}")
    if np.any(np.abs(action) > 1.0):
        raise InputError(f"{name}: action values must lie in [-1, 1]")
    return action


def fixed_gain_factory(name: str, env: EnvConfig):
    """(policy factory taking the env, description) of ``hand-tuned``, ``best-fixed`` or a
    gain file for the env ``env``; the file is read and checked now, before any episode runs."""
    if name == "hand-tuned":
        return (lambda env: constant_policy(hand_tuned_action(env.gain_box))), {"controller": name}
    path = None if name == "best-fixed" else Path(name)
    if path is not None and not path.is_file():
        raise InputError(f"controller {name!r} is neither one of {', '.join(FIXED_CONTROLLERS)} "
                         f"nor an existing file or run folder")
    record = load_fixed_gains(path, env.configuration, env.reading)
    fixed_gain_action(record, env.gain_box(), repr(name))

    def factory(env: ReachEnv) -> Policy:
        return constant_policy(fixed_gain_action(record, env.gain_box, repr(name)))

    return factory, {"controller": name, "fixed_gains": record.get("gains")}
