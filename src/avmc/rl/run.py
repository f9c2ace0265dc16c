"""A trained run, opened in one place: its layout, typed config, model, normalisation, stage.

The layout (``rl/train.py`` writes it, docs/training.md describes it)::

    RUN/                      a training run folder
      config.json             the TrainConfig it was trained with
      model.zip               the final policy (any SB3 algorithm)
      vecnormalize.pkl        its observation normalisation (when it had one)
      checkpoints/model_N.zip, vecnormalize_N.pkl
    ROOT/seed-<n>/            one run per seed (``avmc train --seeds``)
    REFINEMENT/stage-<s>/     one run per refinement stage (``avmc refine``)

Everything that opens a trained policy goes through :class:`TrainedRun`; nothing else spells
``seed-*``, ``stage-*`` or ``model.zip``. Loading the model imports Stable-Baselines3 (and torch)
on first use only, so the layout is cheap to import.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from avmc.control.configuration import CONFIGURATIONS
from avmc.envs.config import EnvConfig
from avmc.errors import InputError, validation_message
from avmc.evaluation.episode import Policy
from avmc.evaluation.records import read_learning_curve, read_record
from avmc.rl.unpickling import load_model, read_vec_normalize

__all__ = ["MODEL_FILE", "conditioned_policy", "RecurrentPolicy", "TrainedRun", "algorithm_class",
           "checkpoint_models", "learning_curve", "start_folder",
           "policy_from_model", "run_folder", "run_folders", "seed_folder", "seed_folders",
           "stage_folder", "stage_folders", "stage_of", "zoo_model"]

MODEL_FILE = "model.zip"
CONFIG_FILE = "config.json"
NORMALISATION_FILE = "vecnormalize.pkl"


def start_folder(run_dir: Path) -> Path:
    """Where a conditioned run keeps its distilled start (``start/model.zip`` and its
    ``vecnormalize.pkl``): the policy before PPO, a run of its own to evaluate."""
    return Path(run_dir) / "start"


def checkpoint_models(run_dir: Path) -> list[tuple[int, Path]]:
    """(steps, model file) of a run's checkpoints, oldest first."""
    found = [(int(p.stem.split("_")[-1]), p) for p in (Path(run_dir) / "checkpoints").glob(
        "model_*.zip") if p.stem.split("_")[-1].isdigit()]
    return sorted(found)


def seed_folder(root: Path, seed: int) -> Path:
    """The run folder of one seed under a multi-seed run folder."""
    return Path(root) / f"seed-{seed}"


def seed_folders(root: Path, holding: str = MODEL_FILE) -> list[Path]:
    """The run folders of the seed-N folders under ``root`` (each itself, or a study job's run
    or last stage: :func:`run_folder`) that hold ``holding`` (a finished policy by default)."""
    found = (run_folder(p) for p in sorted(Path(root).glob("seed-*")))
    return [p for p in found if (p / holding).exists()]


def unfinished_seeds(root: Path) -> list[Path]:
    """The seed-N folders under ``root`` that hold no finished policy yet."""
    return [p for p in sorted(Path(root).glob("seed-*"))
            if p.is_dir() and not (run_folder(p) / MODEL_FILE).exists()]


def stage_folder(refinement: Path, stage: int) -> Path:
    """The run folder of one refinement stage."""
    return Path(refinement) / f"stage-{stage}"


def stage_folders(refinement: Path) -> list[Path]:
    """The stage-N folders of a refinement, in stage order."""
    found = [p for p in Path(refinement).glob("stage-*") if p.name[6:].isdigit()]
    return sorted(found, key=stage_of)


def stage_of(folder: Path) -> int:
    """The refinement stage a run folder is (stage-N), 1 for a plain run."""
    name = Path(folder).name
    return int(name.split("-")[-1]) if name.startswith("stage-") else 1


def run_folder(path: Path) -> Path:
    """The run folder ``path`` names: itself, or, for a study's training job folder, its
    ``run/`` or the last stage of its ``refine/``; for a refinement folder, its last stage."""
    path = Path(path)
    if not path.is_dir() or (path / MODEL_FILE).exists():
        return path
    if (path / "run" / MODEL_FILE).exists():
        return path / "run"
    for refinement in (path / "refine", path):
        stages = [p for p in stage_folders(refinement) if (p / MODEL_FILE).exists()]
        if stages:
            return stages[-1]
    return path


def run_folders(path: Path, holding: str = MODEL_FILE) -> list[Path]:
    """The run folders ``path`` names that hold ``holding`` (a finished policy by default):
    ``path`` itself (a run, a model file, a study's job folder, a refinement), or its seed-N
    runs."""
    path = Path(path)
    if (run_folder(path) / holding).exists() or (holding == MODEL_FILE and not path.is_dir()):
        return [run_folder(path)]
    if holding == MODEL_FILE and (zoo := zoo_model(path)) is not None:
        return [zoo]
    seeds = seed_folders(path, holding)
    if not seeds:
        what = {MODEL_FILE: "trained policy", "curve.csv": "learning curve",
                "updates.csv": "record of updates"}.get(holding, holding)
        raise InputError(f"{path} holds no {what} ({holding}) yet")
    return seeds


def zoo_model(folder: Path) -> Path | None:
    """The final model of an rl-zoo3 experiment folder (``logs/ppo/ENV_1/``: ``ENV.zip`` beside
    ``ENV/config.yml``, its VecNormalize statistics in ``ENV/vecnormalize.pkl``), or None."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    found = sorted(z for z in folder.glob("*.zip") if (folder / z.stem / "config.yml").exists())
    return found[0] if len(found) == 1 else None


def learning_curve(folder: Path) -> dict[str, np.ndarray] | None:
    """The learning curve of a run folder (its curve.csv columns); of a refinement stage,
    the stages up to it joined, their steps continued from one stage to the next."""
    folder = Path(folder)
    if not folder.name.startswith("stage-"):
        return read_learning_curve(folder)
    parts, offset = [], 0
    for stage in stage_folders(folder.parent):
        if stage_of(stage) > stage_of(folder):
            break
        part = read_learning_curve(stage)
        if part is not None:
            part["timesteps"] = part["timesteps"] + offset
            parts.append(part)
        if (stage / "status.json").exists():
            offset += read_record(stage / "status.json", "run status",
                                  required={"num_timesteps": int})["num_timesteps"]
    if not parts:
        return None
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _model_file(path: Path) -> Path:
    path = run_folder(Path(path))
    if path.is_dir():
        path = path / MODEL_FILE
    if path.suffix != ".zip" or not path.is_file():
        raise InputError(f"no trained policy at {path} (expected a run folder with {MODEL_FILE} "
                         f"or a .zip model file)")
    return path


def _saved_data(model_path: Path) -> dict:
    """The JSON an SB3 model zip keeps its class and spaces in ({} if unreadable)."""
    try:
        with zipfile.ZipFile(model_path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return {}
    return data if isinstance(data, dict) else {}


def _saved_shape(model_path: Path, space: str) -> tuple[int, ...] | None:
    try:
        return tuple(int(n) for n in _saved_data(model_path)[space]["_shape"])
    except (KeyError, TypeError, ValueError):
        return None


def _saved_algorithm(model_path: Path) -> str | None:
    """The SB3 algorithm a model zip was saved by (its policy class's package; for the shared
    actor-critic policy, PPO's or A2C's settings), or None."""
    data = _saved_data(model_path)
    try:
        module = data["policy_class"]["__module__"]  # e.g. stable_baselines3.sac.policies
    except (KeyError, TypeError):
        return None
    if module.startswith("avmc.rl.lyapunov"):
        return "lyapunov-ppo"
    parts = module.split(".")
    if len(parts) < 3 or parts[0] not in ("stable_baselines3", "sb3_contrib"):
        return None
    if parts[1] == "common":  # ActorCriticPolicy: PPO has a clip range, A2C none
        return "ppo" if "clip_range" in data else "a2c" if "n_steps" in data else None
    return parts[1]


def algorithm_class(algo: str) -> type:
    """The SB3 class that trains and loads ``algo``: ours (ppo, lyapunov-ppo) or any algorithm
    of stable_baselines3 / sb3_contrib by its module name (sac, td3, a2c, tqc, ...)."""
    if algo == "lyapunov-ppo":
        from avmc.rl.lyapunov import LyapunovPPO

        return LyapunovPPO
    if algo == "ppo":  # SB3's PPO with the fused learner (a PPO subclass, rl/fused.py)
        from avmc.rl.fused import FusedPPO

        return FusedPPO
    import importlib

    for package in ("stable_baselines3", "sb3_contrib"):
        try:
            module = importlib.import_module(package)
        except ImportError:
            continue
        found = getattr(module, algo.upper(), None)
        if isinstance(found, type):
            return found
    raise InputError(f"unknown SB3 algorithm {algo!r} (install sb3-contrib for its algorithms)")


def policy_from_model(model, vec_normalize) -> Policy:
    """Deterministic actions of an SB3 ``model`` on raw observations (normalised as in
    training when ``vec_normalize`` is given): in NumPy for the policies PPO trains here, SB3's
    ``predict`` for any other (rl/fused.py, :func:`deterministic_numpy_policy`)."""
    from avmc.rl.fused import deterministic_numpy_policy

    if hasattr(model.policy, "lstm_actor"):  # sb3-contrib's RecurrentPPO: it has a memory
        return RecurrentPolicy(model, vec_normalize)
    fast = deterministic_numpy_policy(model.policy)

    def act(obs):
        if vec_normalize is not None:
            obs = vec_normalize.normalize_obs(obs)
        if fast is not None:
            return fast(obs)
        action, _ = model.predict(obs, deterministic=True)
        return action

    return act


def conditioned_policy(policy: Policy, features: np.ndarray) -> Policy:
    """A conditioned policy held at one Guidance: ``features`` (``guidance_features``) appended
    to every observation before ``policy`` (which normalises, if it was trained so) sees it."""
    features = np.asarray(features)
    as_dtype = {}  # the features cast once per observation dtype, not every step

    def act(obs: np.ndarray) -> np.ndarray:
        cast = as_dtype.get(obs.dtype)
        if cast is None:
            cast = as_dtype[obs.dtype] = features.astype(obs.dtype)
        return policy(np.concatenate([obs, cast]))

    if hasattr(policy, "reset"):
        act.reset = policy.reset
    return act


class RecurrentPolicy:
    """A recurrent SB3 model (sb3-contrib's RecurrentPPO) as a :data:`Policy`: its LSTM state
    is carried from step to step and started afresh by :meth:`reset` (each episode), as its
    ``predict(obs, state, episode_start)`` expects."""

    def __init__(self, model, vec_normalize=None) -> None:
        self.model, self.vec_normalize = model, vec_normalize
        self.reset()

    def reset(self) -> None:
        self.state, self.episode_start = None, np.ones(1, dtype=bool)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.vec_normalize is not None:
            obs = self.vec_normalize.normalize_obs(obs)
        action, self.state = self.model.predict(obs, state=self.state,
                                                episode_start=self.episode_start,
                                                deterministic=True)
        self.episode_start = np.zeros(1, dtype=bool)
        return action


@dataclass(frozen=True)
class TrainedRun:
    """One trained policy: a run folder, or a model .zip beside its run's files."""

    path: Path  # as given: the run folder or the model file
    model_path: Path
    # the VecNormalize file to use instead of the one beside the model, or "none": the model
    # takes raw observations (``avmc eval --vecnormalize``)
    normalisation: str | None = None

    @classmethod
    def open(cls, path: Path, normalisation: str | None = None) -> TrainedRun:
        """The run at ``path`` (a run folder or a model file); InputError if there is none.
        ``normalisation``: a VecNormalize file to use instead of the one beside the model, or
        ``"none"`` (raw observations)."""
        if normalisation not in (None, "none") and not Path(normalisation).is_file():
            raise InputError(f"--vecnormalize {normalisation}: no such file (give the "
                             f"VecNormalize statistics the model was trained with, or none)")
        return cls(Path(path), _model_file(Path(path)), normalisation)

    @classmethod
    def open_all(cls, path: Path, normalisation: str | None = None) -> list[TrainedRun]:
        """``path`` as one run, or its seed-N runs."""
        return [cls.open(p, normalisation) for p in run_folders(Path(path))]

    @property
    def folder(self) -> Path:
        return self.model_path.parent

    @property
    def config_path(self) -> Path | None:
        """The run's config.json (a checkpoint's is one folder up), or None for a bare zip."""
        for folder in (self.folder, self.folder.parent):
            if (folder / CONFIG_FILE).exists():
                return folder / CONFIG_FILE
        return None

    @cached_property
    def record(self) -> dict[str, Any]:
        """The training config as stored (JSON); empty for a bare zip."""
        path = self.config_path
        return read_record(path, "run config", typed={"env": dict, "algo": str,
                                                      "guidance": dict}) if path else {}

    @property
    def algo(self) -> str:
        return self.record.get("algo") or _saved_algorithm(self.model_path) or "ppo"

    @property
    def recorded(self) -> bool:
        """Whether the run's training config is there (a bare zip has none)."""
        return bool(self.record)

    @property
    def env(self) -> EnvConfig:
        """The env settings the policy was trained in; for a bare zip, the defaults on the node
        configuration its action size implies."""
        if self.recorded:
            try:
                return EnvConfig(**self.record.get("env", {}))
            except ValidationError as err:
                where = f"run config {self.config_path}"
                raise InputError(validation_message(err, where)) from None
        shape = _saved_shape(self.model_path, "action_space")
        by_size = {EnvConfig(configuration=c).gain_box().action_dim: c for c in CONFIGURATIONS}
        configuration = by_size.get(shape[0]) if shape is not None and len(shape) == 1 else None
        return EnvConfig() if configuration is None else EnvConfig(configuration=configuration)

    def check_env(self, env: EnvConfig) -> None:
        """InputError unless the model's observation and action sizes are the env's."""
        from avmc.envs.reach import ReachEnv
        from avmc.llm.conditioning import GUIDANCE_FEATURES

        reach = ReachEnv(config=env)
        observed = reach.observation_space.shape[0] + (
            len(GUIDANCE_FEATURES) if self.conditioned else 0)
        for space, size in (("observation_space", observed),
                            ("action_space", reach.action_space.shape[0])):
            shape = _saved_shape(self.model_path, space)
            if shape is not None and shape != (size,):
                raise InputError(
                    f"{self.path} expects {space.split('_')[0]}s of size {shape[0]}, the env "
                    f"({env.configuration}, {env.reading}) has {size}; give the env options it "
                    f"was trained with (--nodes, ...)")

    @property
    def normalisation_path(self) -> Path | None:
        """The VecNormalize file beside the model: vecnormalize.pkl (a run folder),
        vecnormalize_N.pkl (a checkpoint), <model>_vecnormalize.pkl (a bare zip) or
        <model>/vecnormalize.pkl (an rl-zoo3 experiment)."""
        if self.normalisation is not None:
            return None if self.normalisation == "none" else Path(self.normalisation)
        steps = self.model_path.stem.split("_")[-1]
        for candidate in (self.folder / NORMALISATION_FILE,
                          self.folder / f"vecnormalize_{steps}.pkl",
                          self.folder / f"{self.model_path.stem}_vecnormalize.pkl",
                          self.folder / self.model_path.stem / NORMALISATION_FILE):
            if candidate.exists():
                return candidate
        return None

    @property
    def guidance(self):
        """A refined stage's Guidance (its gain priors bound the policy), or None."""
        from avmc.llm.guidance import Guidance

        record = self.record.get("guidance")
        if record is None:
            return None
        try:
            return Guidance(**record)
        except ValidationError as err:
            raise InputError(validation_message(err, f"run config {self.config_path}: guidance"))\
                from None

    @property
    def arrays_path(self) -> Path | None:
        """The NumPy copy of a finished policy beside its model.zip (``policy.npz``, written
        for conditioned runs), unless another normalisation is asked for."""
        from avmc.rl.inference import ARRAYS_FILE

        path = self.folder / ARRAYS_FILE
        if self.normalisation is None and self.model_path.name == MODEL_FILE and path.exists():
            return path
        return None

    @property
    def conditioned(self) -> bool:
        """Whether the policy reads a Guidance in its observation (``avmc train --conditioned``,
        or ``avmc refine --start RUN``: such a policy fine-tuned for its own Guidance)."""
        return (self.record.get("conditioning") is not None
                or bool(self.record.get("observe_guidance")))

    @property
    def serves_one_guidance(self) -> bool:
        """A conditioned policy fine-tuned for one Guidance (its own, served by default)."""
        return bool(self.record.get("observe_guidance"))

    @property
    def stage(self) -> int:
        return stage_of(self.folder)

    def shortfall(self) -> list[str]:
        """What is evaluated short of what the folder asks: a run extended to more steps than
        it finished (its config's budget against its status), a refinement stage after which
        a later stage is unfinished."""
        notes = []
        status = self.folder / "status.json"
        if self.recorded and status.exists() and self.model_path.name == MODEL_FILE:
            done = self.model_steps()
            asked = self.record.get("total_steps")
            if isinstance(asked, int) and isinstance(done, int) and done < asked:
                notes.append(f"{self.folder} trained {done} of the {asked} steps its config "
                             f"asks for (an extension that did not finish): its "
                             f"{MODEL_FILE}, evaluated, stands at {done} steps")
        if self.folder.name.startswith("stage-"):
            later = [p.name for p in stage_folders(self.folder.parent)
                     if stage_of(p) > self.stage and not (p / MODEL_FILE).exists()]
            if later:
                notes.append(f"{self.folder.parent}: {', '.join(later)} not finished: evaluated "
                             f"{self.folder.name}, the last finished stage")
        return notes

    def model_steps(self) -> int | None:
        """The steps the model evaluated was trained for (its own record, not the run's
        status: an extension killed after a checkpoint leaves the finished model behind), or
        None where the file does not say."""
        try:
            with zipfile.ZipFile(self.model_path) as archive:
                steps = json.loads(archive.read("data")).get("num_timesteps")
        except (zipfile.BadZipFile, KeyError, OSError, ValueError, AttributeError,
                RecursionError):
            return None
        return steps if isinstance(steps, int) and not isinstance(steps, bool) else None

    def load_model(self) -> tuple[Any, Any]:
        """(SB3 model, its VecNormalize or None), on the CPU, normalisation frozen; InputError
        if the run was trained on normalised observations and their statistics are gone."""
        damaged = (zipfile.BadZipFile, EOFError, pickle.UnpicklingError, ValueError, KeyError,
                   RuntimeError, AttributeError, ImportError, OSError)
        try:
            model = load_model(algorithm_class(self.algo), self.model_path, device="cpu")
        except InputError:  # said by the reader of its pickled fields
            raise
        except damaged as err:
            if isinstance(err, ImportError) and getattr(err, "name", None):
                raise
            raise InputError(f"{self.model_path} cannot be loaded as an SB3 {self.algo} model "
                             f"({type(err).__name__}: {str(err)[:120]})") from None
        path = self.normalisation_path
        if path is None:
            if (self.normalisation is None and self.recorded
                    and self.record.get("normalize_observations", True)):
                raise InputError(f"{self.folder} was trained on normalised observations but "
                                 f"{NORMALISATION_FILE} is missing: its policy cannot be "
                                 f"evaluated without it")
            return model, None
        vec_normalize = read_vec_normalize(path)  # no code run from it
        vec_normalize.training = False
        return model, vec_normalize

    def policy(self, model: Any = None, vec_normalize: Any = None, guidance: Any = None
               ) -> Policy:
        """The deterministic policy (raw observation -> action), inside a refined stage's gain
        priors; ``model`` and ``vec_normalize`` when already loaded. A conditioned run's
        policy is held at ``guidance`` (a Guidance: the task it serves; required), within its
        gain priors."""
        from avmc.llm.shaping import clip_to_priors, prior_action_bounds

        if self.serves_one_guidance and guidance is None:
            guidance = self.guidance  # the text it was fine-tuned for
        if self.conditioned and guidance is None:
            raise InputError(f"{self.path} is a conditioned policy: it serves the task it is "
                             f"given (avmc eval or render --task TEXT or --guidance FILE.json; "
                             f"TrainedRun.policy(guidance=...))")
        if not self.conditioned and guidance is not None:
            raise InputError(f"{self.path} was trained for one task: it reads no --task or "
                             f"--guidance (train one with avmc train --conditioned)")
        if model is None and self.conditioned and self.arrays_path is not None:
            from avmc.rl.inference import arrays_policy

            policy = arrays_policy(self.arrays_path)  # no torch (rl/inference.py)
        else:
            if model is None:
                model, vec_normalize = self.load_model()
            policy = policy_from_model(model, vec_normalize)
        if guidance is not None and self.conditioned:
            from avmc.llm.conditioning import guidance_features

            policy = conditioned_policy(policy, guidance_features(guidance))
        else:
            guidance = self.guidance
        if guidance is not None:
            policy = clip_to_priors(policy, *prior_action_bounds(guidance, self.env.gain_box()))
        return policy
