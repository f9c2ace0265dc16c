"""``avmc train`` as jobs: one training run folder per seed, run inline or by the job pool."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel

from avmc.experiments.jobs import Job

__all__ = ["TrainRunJob", "TrainRunResult"]


class TrainRunResult(BaseModel):
    state: str
    num_timesteps: int


@dataclass(frozen=True)
class TrainRunJob(Job):
    """Train (start, resume or extend) the run in ``run_dir`` with ``config``."""

    kind = "train-run"
    Result = TrainRunResult

    run_dir: str
    config: dict  # a TrainConfig as JSON
    resume: bool = False
    start: str | None = None  # a conditioned run's start pool (experiments/conditioned.py)

    @property
    def id(self) -> str:
        return Path(self.run_dir).name

    def folder(self, root: Path) -> Path:
        return Path(self.run_dir)

    def run(self, folder: Path, root: Path) -> TrainRunResult:
        from avmc.rl.config import TrainConfig
        from avmc.rl.train import train_run

        config = TrainConfig(**self.config)
        prepare = None
        if self.start is not None:
            from avmc.experiments.conditioned import conditioned_prepare

            prepare = conditioned_prepare(Path(self.start), config)
        status = train_run(Path(self.run_dir), config, resume=self.resume, prepare=prepare)
        return TrainRunResult(state=status["state"], num_timesteps=status["num_timesteps"])
