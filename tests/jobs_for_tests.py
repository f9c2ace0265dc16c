"""A job that only waits, for tests of the job pool (imported by its spawned workers)."""

import time
from dataclasses import dataclass
from pathlib import Path

from avmc.experiments.jobs import Job


@dataclass(frozen=True)
class WaitJob(Job):
    kind = "wait"

    name: str
    seconds: float

    @property
    def id(self) -> str:
        return f"wait/{self.name}"

    def run(self, folder: Path, root: Path) -> dict:
        (folder / "started").write_text("")
        time.sleep(self.seconds)
        return {"waited_s": self.seconds}
