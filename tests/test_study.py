"""The study: executors (local pool and Ray) and the smoke scale end to end."""

import json
import re
from dataclasses import dataclass

import pytest

from avmc.experiments.jobs import job_dir, read_result, run_jobs
from avmc.experiments.report import FIGURES, SECTIONS
from avmc.experiments.study import EvalJob


@dataclass(frozen=True)
class After(EvalJob):
    """An evaluation that needs another job first."""

    after: str = ""

    @property
    def id(self) -> str:
        return "eval/after-broken"

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.after,)


def tiny_jobs():
    broken = EvalJob("4-5-E", 1, baseline="hand-tuned")
    return [
        EvalJob("E", 1, baseline="hand-tuned"),
        EvalJob("4-6-E", 1, baseline="best-fixed"),
        broken,
        After("E", 1, baseline="hand-tuned", after=broken.id),
    ]


@pytest.mark.slow
def test_ray_and_local_executors_agree_and_survive_a_failing_job(tmp_path):
    pytest.importorskip("ray")
    outcomes = {}
    for executor in ("local", "ray"):
        root = tmp_path / executor
        summary = run_jobs(tiny_jobs(), root, executor, workers=2, log=lambda *_: None)
        assert sorted(summary.done) == ["eval/best-fixed/4-6-E", "eval/hand-tuned/E"]
        assert summary.failed == ["eval/hand-tuned/4-5-E"]
        assert summary.blocked == ["eval/after-broken"]
        error = json.loads((job_dir(root, "eval/hand-tuned/4-5-E") / "error.json").read_text())
        assert "4-5-E" in error["error"]
        outcomes[executor] = {j.id: read_result(root, j).summary for j in tiny_jobs()[:2]}
        # a rerun skips what finished and tries the failed job again
        again = run_jobs(tiny_jobs(), root, executor, workers=2, log=lambda *_: None)
        assert sorted(again.skipped) == ["eval/best-fixed/4-6-E", "eval/hand-tuned/E"]
        assert again.done == [] and again.failed == ["eval/hand-tuned/4-5-E"]
    assert outcomes["local"] == outcomes["ray"]
    import ray

    ray.shutdown()


@pytest.mark.slow
def test_smoke_study_end_to_end(tmp_path):
    from avmc.cli import main

    out = tmp_path / "study"
    assert main(["reproduce", "--scale", "smoke", "--out", str(out)]) == 0
    report = (out / "REPORT.md").read_text()
    for section in SECTIONS:
        assert f"## {section}" in report
    for name in FIGURES:
        data = (out / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
        assert f"figures/{name}" in report
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) >= 10
    assert all(c["verdict"] in ("reproduced", "not reproduced", "inconclusive") for c in claims)
    rows = [line for line in report.splitlines() if line.startswith("| ") and "**" in line]
    assert len(rows) == len(claims)
    assert re.search(r"\d+ run now, 0 already finished, 0 failed", report)
    assert "episode.mp4" in report
    # rerunning finishes at once: every job is skipped
    assert main(["reproduce", "--scale", "smoke", "--out", str(out)]) == 0
    assert "0 run now" in (out / "REPORT.md").read_text()
