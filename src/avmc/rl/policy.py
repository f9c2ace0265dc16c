"""Trained policies as plain callables (observation -> action) for the evaluator and renderer.

Runs are opened by :class:`avmc.rl.run.TrainedRun`; the functions here are its short forms.
"""

from __future__ import annotations

from pathlib import Path

from avmc.evaluation.episode import Policy
from avmc.rl.run import TrainedRun, algorithm_class, policy_from_model, run_folders

__all__ = ["algorithm_class", "load_model", "load_policy", "policy_from_model",
           "set_torch_threads", "trained_run_folders"]


def set_torch_threads(n: int) -> None:
    """Torch's intra-op threads for this process (process-wide, as torch has it); the fused
    learner's XLA runs on one thread whatever this says (rl/fused.py)."""
    import torch

    torch.set_num_threads(n)


def load_model(path: Path) -> tuple:
    """(model, its observation normalisation or None, training config as dict) from a run
    folder or a model .zip next to its files."""
    run = TrainedRun.open(path)
    model, vec_normalize = run.load_model()
    return model, vec_normalize, run.record


def load_policy(path: Path) -> tuple[Policy, dict]:
    """(policy, training config as dict) from a run folder or a model .zip next to its files."""
    run = TrainedRun.open(path)
    return run.policy(), run.record


def trained_run_folders(path: Path) -> list[Path]:
    """Run folders (or model files) of a trained controller: ``path`` itself, or its seed-N
    folders that hold a finished policy."""
    return run_folders(path)
