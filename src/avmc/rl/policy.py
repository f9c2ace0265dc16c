"""Trained policies as plain callables (observation -> action) for the evaluator and renderer."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from avmc.envs.reach import EnvConfig
from avmc.errors import InputError
from avmc.evaluation.episode import Policy
from avmc.evaluation.records import read_json
from avmc.llm.guidance import Guidance
from avmc.llm.shaping import clip_to_priors, prior_action_bounds
from avmc.rl.lyapunov import LyapunovPPO

__all__ = ["algorithm_class", "find_model", "load_model", "load_policy", "policy_from_model",
           "set_torch_threads", "trained_run_folders"]


def set_torch_threads(n: int) -> None:
    """Torch's intra-op threads for this process (process-wide, as torch has it)."""
    import torch

    torch.set_num_threads(n)


def algorithm_class(algo: str) -> type[PPO]:
    """The SB3 class that trains (and loads) ``algo``."""
    return LyapunovPPO if algo == "lyapunov-ppo" else PPO


def policy_from_model(model: PPO, vec_normalize: VecNormalize | None) -> Policy:
    """Deterministic actions of ``model`` on raw observations (normalised as in training)."""

    def act(obs: np.ndarray) -> np.ndarray:
        if vec_normalize is not None:
            obs = vec_normalize.normalize_obs(obs)
        action, _ = model.predict(obs, deterministic=True)
        return action

    return act


def find_model(path: Path) -> Path:
    """The model file of a run folder (model.zip) or a model file given directly."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.zip"
    if path.suffix != ".zip" or not path.is_file():
        raise InputError(f"no trained policy at {path} (expected a run folder with model.zip "
                         f"or a .zip model file)")
    return path


def load_model(path: Path) -> tuple[PPO, VecNormalize | None, dict]:
    """(model, its observation normalisation or None, training config as dict) from a run
    folder or a model .zip next to its files."""
    model_path = find_model(path)
    folder = model_path.parent
    config_path = folder / "config.json"
    if not config_path.exists():
        config_path = folder.parent / "config.json"  # a checkpoint inside checkpoints/
    config = read_json(config_path, "run config") if config_path.exists() else {}
    algo = config.get("algo", "ppo")
    model = algorithm_class(algo).load(model_path, device="cpu")
    steps = model_path.stem.split("_")[-1]
    candidates = [folder / "vecnormalize.pkl", folder / f"vecnormalize_{steps}.pkl"]
    vec_normalize = None
    for candidate in candidates:
        if candidate.exists():
            with candidate.open("rb") as f:
                vec_normalize = pickle.load(f)
            vec_normalize.training = False
            break
    return model, vec_normalize, config


def load_policy(path: Path) -> tuple[Policy, dict]:
    """(policy, training config as dict) from a run folder or a model .zip next to its files."""
    model, vec_normalize, config = load_model(path)
    policy = policy_from_model(model, vec_normalize)
    if config.get("guidance") is not None:  # a refined stage: its gain priors are part of it
        box = EnvConfig(**config.get("env", {})).gain_box()
        policy = clip_to_priors(policy, *prior_action_bounds(Guidance(**config["guidance"]), box))
    return policy, config


def trained_run_folders(path: Path) -> list[Path]:
    """Run folders (or model files) of a trained controller: ``path`` itself, or its seed-N
    folders that hold a finished policy."""
    path = Path(path)
    if path.is_dir() and not (path / "model.zip").exists():
        seeds = sorted(p for p in path.glob("seed-*") if (p / "model.zip").exists())
        if not seeds:
            raise InputError(f"{path} holds no trained policy (model.zip) yet")
        return seeds
    return [path]
