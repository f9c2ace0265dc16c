"""The study: executors (local pool and Ray) and the smoke scale end to end."""

import json
import re
from dataclasses import dataclass

import numpy as np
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


@pytest.mark.slow(weight=27)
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


def test_identities_cover_scale_task_advisor_and_reading():
    """Every setting that decides a result is in its job's identity, dependencies included."""
    from avmc.experiments.jobs import _identities
    from avmc.experiments.study import SCALES, Study, StudySettings

    def identities(study):
        return _identities(study.jobs())

    smoke = identities(Study(SCALES["smoke"]))
    quick = identities(Study(SCALES["quick"]))
    assert set(smoke) <= set(quick)  # the same ids ...
    same = {i for i in smoke if smoke[i] == quick[i]}
    assert same == {"video/hand-tuned-4-6-E"}  # ... the same result only where scale is moot
    other_task = identities(Study(SCALES["smoke"], StudySettings(task="never touch it")))
    changed = {i for i in smoke if smoke[i] != other_task[i]}
    assert "train/ours/E/seed-0" in changed and "train/ppo/E/seed-0" not in changed
    assert "eval/ours/E/seed-0/stage-3" in changed  # through its dependency
    assert "eval/hand-tuned/E" not in changed
    literal = identities(Study(SCALES["smoke"], StudySettings(reading="literal")))
    unchanged = {i for i in smoke if smoke[i] == literal[i]}
    assert unchanged == {i for i in smoke if i.startswith("sweep/")}  # they cover every reading


def test_refinements_that_share_a_text_and_a_scene_search_their_start_once():
    """Every refined training of the paper's scene starts at its text's OptimumJob (searched
    once for all seeds and refined methods, from the same best-fixed start refine uses)."""
    from avmc.envs.config import EnvConfig
    from avmc.evaluation.fixed_gains import fixed_gain_action, load_fixed_gains
    from avmc.experiments.spec import METHODS
    from avmc.experiments.study import SCALES, OptimumJob, Study, TrainJob
    from avmc.rl.config import build_config, initial_action

    study = Study(SCALES["quick"])
    jobs = {j.id: j for j in study.jobs()}
    refined = [j for j in jobs.values() if isinstance(j, TrainJob) and METHODS[j.method][1]]
    searched = [j for j in refined if j.start_search is not None]
    assert searched == refined
    for job in searched:
        optimum = jobs[job.start_search]
        assert isinstance(optimum, OptimumJob) and job.start_search in job.needs
        assert (optimum.task, optimum.configuration) == (job.advisor["task"], job.configuration)
        assert (optimum.trials, optimum.episodes_per_trial) == job.stage_start[1:]
        assert optimum.env == job.env and optimum.advisor == job.advisor
        assert (optimum.family, optimum.start_from) == (job.family, job.start_from)
        assert OptimumJob.of_id(optimum.id).id == optimum.id
    searches = {j.start_search for j in searched}
    assert len(searches) <= len(searched) / 2  # each seed and refined method searched its own
    for configuration in ("E", "4-6-E"):  # the OptimumJob's start is refine's own
        env = EnvConfig(configuration=configuration)
        best = fixed_gain_action(load_fixed_gains(None, configuration, env.reading),
                                 env.gain_box(), "best-fixed")
        config = build_config({"env": {"configuration": configuration}})
        assert np.allclose(initial_action(config), best)


@pytest.mark.slow(weight=90)
def test_smoke_study_interrupted_resumed_and_rerun(tmp_path):
    """Ctrl-C stops the whole study at once; a rerun resumes, then skips everything."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from avmc.cli import main

    out = tmp_path / "study"
    process = subprocess.Popen([sys.executable, "-m", "avmc.cli", "reproduce", "--scale",
                                "smoke", "--out", str(out)], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    for line in process.stdout:
        lines.append(line)
        if line.startswith("finished "):
            break
    os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    start = time.time()
    rest = process.communicate(timeout=60)[0]
    assert process.returncode == 130 and time.time() - start < 20
    assert "interrupted" in rest and "rerun the same command to resume" in rest
    # the scheduler may hand the worker that just finished its next job before the signal
    # lands (one line at most); nothing else starts, and nothing finishes afterwards (below)
    assert rest.count("started ") <= 1
    finished = sorted(p.parent for p in (out / "jobs").rglob("result.json"))
    time.sleep(3)
    assert sorted(p.parent for p in (out / "jobs").rglob("result.json")) == finished
    assert finished
    # the rerun resumes: what finished is kept, the rest runs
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
    section = report.split("## Claims")[1].split("### Seed level")[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "**" in line]
    assert len(rows) == len(claims)
    readings = report.split("## Readings of the paper")[1].split("## Figures")[0]
    from avmc.envs.readings import READINGS

    assert all(f" {name}" in readings for name in READINGS)  # a column per reading
    assert re.search(rf"\d+ run now, {len(finished)} already finished, 0 failed", report)
    assert "episode.mp4" in report and "### Seed level" in report
    assert "jobs run by a local pool of 2" in report  # who ran the jobs (Clients IV item 12)
    # rerunning finishes at once: every job is skipped
    assert main(["reproduce", "--scale", "smoke", "--out", str(out)]) == 0
    assert "0 run now" in (out / "REPORT.md").read_text()
    # the docs' marked sections are regenerated from the report, the rest of the page kept
    page = tmp_path / "study.md"
    marked = [f"<!-- avmc:begin smoke {name} -->\nold\n<!-- avmc:end smoke {name} -->"
              for name in ("claims", "headroom", "certificate")]
    page.write_text("# Our page\n\n" + "\n\nprose\n\n".join(marked) + "\n")
    assert main(["docs", "study", "--study", f"smoke={out}", "--out", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# Our page") and text.count("prose") == 2 and "old" not in text
    assert "avmc reproduce --scale smoke" in text and text.count("| ") > len(claims)
    assert main(["docs", "study", "--study", f"smoke={tmp_path}", "--out", str(page)]) == 2
    # the dynamic family's stability rows; the paper's constant law is the shipped best-fixed
    dynamic = report.split("## Stability in the `dynamic` family")[1].split("\n## ")[0]
    for label in ("paper's best-fixed", "family's constant gains", "`ppo`", "`lyapunov`",
                  "`ours`"):
        assert f"| {label} |" in dynamic
    assert "Lyapunov PPO against PPO, seed by seed" in dynamic
    from avmc.envs.config import EnvConfig
    from avmc.evaluation.fixed_gains import fixed_gain_action, load_fixed_gains

    constant = json.loads((out / "jobs/schedule/paper/constant/result.json").read_text())
    shipped = fixed_gain_action(load_fixed_gains(None, "4-6-E"), EnvConfig().gain_box())
    assert np.allclose([c[0] for c in constant["coefficients"]], shipped)
    # one family's jobs alone (all finished here): a report of its sections only
    assert main(["reproduce", "--scale", "smoke", "--only-family", "dynamic", "--out",
                 str(out)]) == 0
    family = (out / "REPORT.md").read_text()
    assert "the `dynamic` family only" in family and "## Claims" not in family
    assert "## Stability in the `dynamic` family" in family and "0 run now" in family


def test_job_costs_sum_each_kinds_own_wall_time(tmp_path):
    from avmc.evaluation.records import write_json
    from avmc.experiments.report import job_costs

    for i, (kind, wall) in enumerate([("train", 60.0), ("train", 120.0), ("eval", 30.0)]):
        folder = tmp_path / "jobs" / f"job-{i}"
        folder.mkdir(parents=True)
        write_json(folder / "job.json", {"id": f"job-{i}", "kind": kind})
        write_json(folder / "result.json", {"wall_s": wall})
    (tmp_path / "jobs" / "unfinished").mkdir()
    write_json(tmp_path / "jobs" / "unfinished" / "job.json", {"id": "u", "kind": "eval"})
    assert job_costs(tmp_path) == [("train", 2, 3.0), ("eval", 1, 0.5)]
