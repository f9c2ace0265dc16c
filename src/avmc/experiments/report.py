"""REPORT.md of a study: each section assembled from the study's results and its own settings.

The claims and how they are judged are in experiments/claims.py (the paper's numbers typed
once), the figures in experiments/plots.py, the results read by experiments/results.py; this
module only writes text. Verdicts, per claim, on per-episode values pooled over seeds:

* comparisons (A better than B): Welch's t-test, two-sided, alpha = 0.05. "reproduced" if the
  difference is significant in the claimed direction; "not reproduced" if the point estimate goes
  the other way (significantly or not); "inconclusive" if it goes the claimed way but not
  significantly;
* thresholds (a force above the paper's level): "reproduced" if the 95 % CI lies above, "not
  reproduced" if below, else "inconclusive";
* heatmap trends: the slope of the cell means against alpha (least squares over the grid), with
  its p-value, judged like a comparison.
"""

from __future__ import annotations

import platform
from pathlib import Path

from avmc.envs.config import EnvConfig
from avmc.envs.readings import DEFAULT_READING, reading_settings
from avmc.errors import InputError
from avmc.evaluation.records import read_json, write_json, write_text
from avmc.experiments.claims import Claim, claims, fmt, trained_mechanism
from avmc.experiments.conditioned_report import conditioned_section
from avmc.experiments.headroom import family_headroom
from avmc.experiments.jobs import RunSummary, job_dir
from avmc.experiments.plots import FIGURES, draw_study_figures
from avmc.experiments.results import Results
from avmc.experiments.spec import (
    CONFIGURATIONS,
    FAMILIES,
    HEATMAP_CONFIGURATION,
    METHODS,
    TEXT_CONFIGURATION,
)
from avmc.experiments.stability_family import stability_section
from avmc.experiments.study import Study
from avmc.experiments.sweeps import SweepResult, sweep_table
from avmc.experiments.text_behaviour import figure_samples, text_section

__all__ = ["FIGURES", "SECTIONS", "seed_level_rows", "write_report"]

SECTIONS = ("Setup", "Claims", "Readings of the paper", "Adaptation headroom",
            "Stability in the `dynamic` family", "Stability certificate", "From text to behaviour",
            "One policy for every text",
            "Figures", "Advisor", "Videos", "Differences from the paper", "Jobs")


# ----------------------------------------------------------------------------- readings
def readings_section(study: Study, sweeps: dict[str, SweepResult], trained: list[str]
                     ) -> list[str]:
    """The mechanism claims under every reading (fixed gains) beside the trained study's."""
    chosen = study.settings.reading
    lines = ["## Readings of the paper", "",
             "The paper's text leaves open where links 4 and 6 are pulled (eq. 1) and which "
             "torque eq. 9 charges; `envs/readings.py` names the readings, docs/design-choices.md "
             f"says why `{DEFAULT_READING}` is the default. This study ran under `{chosen}`. "
             "Each cell judges one of the paper's mechanism claims from fixed-gain sweeps "
             "(experiments/sweeps.py, `avmc sweep`: the same constant gains on every node, "
             f"held-out scenarios, {study.scale.heatmap_episodes} episodes per cell). The last "
             "column is the trained study's own verdict (ours; the 4-6-E heatmap).", ""]
    lines += sweep_table(sweeps, chosen, trained)
    return lines


# ----------------------------------------------------------------------------- headroom
def headroom_section(r: Results, only: str | None = None) -> list[str]:
    """Best constant gains, each gain law, and the learned policies, per task family (or of
    the family ``only``)."""
    study = r.study
    lines = ["## Adaptation headroom", "",
             "How much can adapting the gains gain at all? Each gain law (experiments/"
             "schedules.py) is tuned like best-fixed (CMA-ES, "
             f"{study.scale.schedule_trials} trials × {study.scale.schedule_episodes_per_trial} "
             "training scenarios; `constant` *is* best-fixed, tuned here for the family) and "
             "evaluated on the held-out scenarios; the learned policies start at the "
             "family's constant gains. `paper` is the paper's task (its learned rows are the "
             "study's own 4-6-E policies); `fragile` is ours: each obstacle's cost of being "
             "pressed (the λ_F scale) log-uniform in 0.01–100 and shown to the policy, so that "
             "the best gains differ from episode to episode; `dynamic` is ours too (its "
             "stability is the next section). Return: mean ± 95 % CI over "
             "episodes. Against the family's constant gains: a law paired episode by episode "
             "(the same held-out scenarios), a learned policy by Welch (pooled over seeds). "
             "The share of the headroom a learned policy claims is given only where the best "
             "law's gain is significant.", ""]
    for name, family in FAMILIES.items():
        table = family_headroom(r, name) if only in (None, name) else None
        if table is None:
            continue
        lines += [f"**{name}** ({family.configuration})", "",
                  "| controller | return | final error (m) | peak F_rep (N) | vs constant |",
                  "|---|---|---|---|---|"]
        lines += [f"| {row.label} | {fmt(row.returns, '', 2)} | {fmt(row.final_error_m, '', 3)} "
                  f"| {fmt(row.peak_force_n, '', 1)} | {row.versus} |" for row in table.rows]
        lines += ["", table.verdict + ".", ""]
    return lines


def certificate_section(r: Results) -> list[str]:
    """The certificate checks beside the paper's stability claim (the tables ``avmc certify``
    prints)."""
    from avmc.rl.certificate import certificate_tables

    lines = ["## Stability certificate", "",
             "The paper: \"Lyapunov-based RL enforces theoretical stability constraints\". "
             "Checked (rl/certificate.py, `avmc certify`) on fresh held-out rollouts and on "
             "sampled workspace states, every seed, inside the stated region: outside the "
             "ultimate-boundedness ball of the Lyapunov settings (at rest the hand within its "
             "radius of the target; docs/stability.md) and not where an obstacle blocks the "
             "way (a moving obstacle touches the arm; for a candidate without the energy term "
             "also any contact, or an obstacle on the straight path to the target). The "
             "learned critic against eq. 7; the closed loop's stored energy V (kinetic + "
             "virtual springs + obstacle springs + a payload's weight) against non-increase at "
             "the step's "
             "gains, and the strict energy V + eps dU/dt against a strict decrease; *along* "
             "charges the gain change between steps too. A rate over sampled states, not a "
             "proof: no formal verification of the critic is attempted.", ""]
    rows, figures = [], []
    for job in r.study.certifications():
        result = r.study.result(r.root, job)
        if result is not None:
            rows.append((f"`{job.train}`", result.model_dump()))
            figures.append(f"[{job.train}](jobs/{job.id}/certificate.png)")
    lines += certificate_tables(rows)
    if figures:
        lines += ["", "Figures: " + ", ".join(figures) + "."]
    return lines


# ----------------------------------------------------------------------------- seed level
def seed_level_rows(r: Results) -> list[str]:
    """IQM over seeds of each method's per-seed mean, with 95 % stratified-bootstrap CIs."""
    lines = ["| method | configuration | seeds | final error IQM (m) [95 % CI] | "
             "return IQM [95 % CI] |", "|---|---|---|---|---|"]
    rows = [(m, c) for m in ("ppo", "ours") for c in CONFIGURATIONS]
    rows += [(m, HEATMAP_CONFIGURATION) for m in ("lyapunov", "advisor")]
    for method, configuration in rows:
        cells = []
        n = 0
        for key, digits in (("final_error_m", 3), ("episode_return", 1)):
            n, point, low, high = r.seed_iqm(method, configuration, key)
            cells.append("missing" if not n else
                         f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]")
        lines.append(f"| {method} | {configuration} | {n} | {cells[0]} | {cells[1]} |")
    return lines


# ----------------------------------------------------------------------------- the report
def setup_section(study: Study, wall_s: float, total_wall_s: float | None,
                  executor: str = "local") -> list[str]:
    """What the study ran with: scale, evaluation, scenarios, gains, reading, machine."""
    scale, env = study.scale, EnvConfig(**study.settings.env_config)
    (kp_low, kp_high), (kd_low, kd_high) = env.stiffness_range_n_per_m, env.damping_range_n_s_per_m
    torque = "the paper's" if env.torque_limit == "paper" else "Franka's"
    return ["## Setup", "",
            f"* Seeds {list(scale.seeds)}; {scale.steps} environment steps per training run "
            f"(refined runs: 3 stages sharing them); rollout {scale.rollout_steps}, "
            f"{scale.n_envs} envs; PPO settings of the paper otherwise (docs/training.md).",
            f"* Held-out evaluation: {scale.eval_episodes} episodes per policy (baselines: "
            f"{scale.eval_episodes * len(scale.seeds)}), eval stream seed 0; the advisor's "
            "feedback uses another stream.",
            "* Scenarios: target and start pose randomised, one compliant sphere 0–10 cm back "
            "along the approach line and 2–6 cm off it, radius 4–6 cm, stiffness 300–5000 N/m "
            "(log-uniform).",
            f"* Gains: Kp {kp_low:g}–{kp_high:g} N/m, Kd {kd_low:g}–{kd_high:g} N s/m "
            f"({env.gain_scale}-uniform in the action), α, β in [0, 1]; torque limits: "
            f"{torque}" + (f"; safety filter `{env.safety_filter}`"
                           if env.safety_filter != "none" else "") + ".",
            f"* Reading of the paper's text: `{study.settings.reading}` "
            f"({_reading_text(study.settings.reading)}; docs/design-choices.md); the "
            "mechanism claims under every reading are in \"Readings of the paper\".",
            f"* Advisor: `{study.settings.llm}`; heatmap grid α, β ∈ "
            f"{list(scale.heatmap_grid)}, {scale.heatmap_episodes} episodes per cell"
            + ("; also retrained per cell." if scale.retrain_heatmap else "."),
            f"* Machine: {platform.machine()}, {platform.system()}, Python "
            f"{platform.python_version()}; jobs run by {executor}; wall time "
            f"{wall_s / 60:.1f} min"
            + (f" ({total_wall_s / 60:.1f} min with the earlier invocations)."
               if total_wall_s is not None and total_wall_s > wall_s + 1.0 else "."), ""]


def claims_section(r: Results, rows: list[Claim]) -> list[str]:
    """The claims table and the seed-level table."""
    lines = ["## Claims", "",
             "Mean ± 95 % CI (Student t) over seeds × episodes; tests as in "
             "`avmc.experiments.claims`.", "",
             "| claim | paper | ours | test | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c.claim} | {c.paper} | {c.ours} | {c.test} | **{c.verdict}** |" for c in rows]
    lines += ["", "### Seed level", "",
              "Episodes of one seed share a policy, so the pooled intervals above treat them as "
              "more independent than they are. Here each seed is one score (its mean over the "
              "held-out episodes): the interquartile mean over seeds with a 95 % stratified-"
              "bootstrap interval (2000 resamples of the seeds), as rliable reports it. With "
              "few seeds the interval is wide; that is the honest width.", ""]
    return lines + seed_level_rows(r)


def advisor_section(r: Results) -> list[str]:
    """Each refined training's advisor calls, stage by stage."""
    study, lines = r.study, ["## Advisor", ""]
    for method, configuration in study.runs:
        if not METHODS[method][1]:
            continue
        for seed in r.scale.seeds:
            job = study.train(method, configuration, seed)
            result = r.result(job)
            if result is None or not result.advisor:
                continue
            stages = "; ".join(_stage_text(a) for a in result.advisor)
            lines.append(f"* `{job.id}` ({result.advisor[0]['backend']}): {stages}")
    return lines + ["", "Full transcripts: "
                    "`jobs/train/<method>/<configuration>/seed-N/refine/llm/`."]


def videos_section(r: Results) -> list[str]:
    lines = ["## Videos", ""]
    for job in r.study.videos():
        video = r.result(job)
        if video is not None:
            lines.append(f"* [{job.name}](jobs/{job.id}/episode.mp4) — final error "
                         f"{video.final_error_m:.3f} m")
    return lines


def differences_section(study: Study) -> list[str]:
    scale, llm = study.scale, study.settings.llm
    return ["## Differences from the paper", "",
            "* MuJoCo instead of Webots; our own Panda MJCF (Franka DH, published inertias).",
            "* Compliant obstacles as explicit penalty springs; our scenario distribution.",
            f"* The reading `{study.settings.reading}` of eqs. 1 and 9 "
            "(docs/design-choices.md, where the literal reading is one flag away).",
            "* Lyapunov PPO is our definition (the paper publishes none): critic on the cost-"
            "to-go, descent violation, dual ascent, GAE of the violation (docs/training.md).",
            f"* Advisor `{llm}`" + (" (rules + sentence encoder) instead of GPT-4o."
                                    if llm == "offline" else "."),
            f"* Scale `{scale.name}`: {len(scale.seeds)} seeds × {scale.steps} steps "
            "(the paper: 5 × 300 000)."]


def job_costs(root: Path) -> list[tuple[str, int, float]]:
    """(job kind, count, job-minutes) over the finished jobs under ``root``, dearest first:
    each job's own wall time (result.json), whichever invocation ran it."""
    totals: dict[str, list[float]] = {}
    for result in sorted(Path(root).glob("**/result.json")):
        spec = result.with_name("job.json")
        if not spec.exists():
            continue
        try:
            kind = read_json(spec, "job")["kind"]
            wall = float(read_json(result, "job result").get("wall_s", 0.0))
        except (InputError, KeyError, TypeError, ValueError):
            continue  # a damaged record: the Jobs list says which jobs reran
        totals.setdefault(kind, []).append(wall)
    rows = [(kind, len(walls), sum(walls) / 60.0) for kind, walls in totals.items()]
    return sorted(rows, key=lambda row: -row[2])


def jobs_section(root: Path, summary: RunSummary) -> list[str]:
    lines = ["## Jobs", "",
             f"{len(summary.done)} run now, {len(summary.skipped)} already finished, "
             f"{len(summary.failed)} failed, {len(summary.blocked)} blocked by a failure."]
    costs = job_costs(root)
    if costs:
        total = sum(minutes for _, _, minutes in costs) or 1.0
        lines += ["", "What each kind of job cost (its own wall time, summed over jobs; the "
                  "study runs two at a time):", "",
                  "| job kind | count | job-minutes | share |", "|---|---|---|---|"]
        lines += [f"| {kind} | {count} | {minutes:.1f} | {minutes / total:.0%} |"
                  for kind, count, minutes in costs]
        lines.append(f"| all | {sum(c for _, c, _ in costs)} | {total:.1f} | |")
        lines.append("")
    lines += [f"* rerun `{job_id}` (its earlier result was stale or not valid)"
              for job_id in summary.rerun]
    if summary.lost:
        lines += [f"* **{summary.lost}**: the jobs it ran are lost, those after them never "
                  f"started; rerun the same command against a live cluster to resume"]
    for job_id in summary.failed:
        path = job_dir(root, job_id) / "error.json"
        error = (read_json(path, "job error")["error"] if path.exists()
                 else summary.lost or "no error recorded")
        lines.append(f"* failed `{job_id}`: {error}")
    return lines + [f"* blocked `{job_id}`" for job_id in summary.blocked]


def write_report(root: Path, study: Study, summary: RunSummary, wall_s: float,
                 total_wall_s: float | None = None, executor: str = "local") -> Path:
    """REPORT.md, claims.json and the figures of the study in ``root``."""
    root = Path(root)
    r = Results(root, study)
    heat, _ = r.heatmaps()
    sweeps = r.sweeps()
    draw_study_figures(r, figure_samples(root, study), TEXT_CONFIGURATION, root / "figures")
    rows = claims(r, heat)
    lines = [f"# avmc study — scale `{study.scale.name}`", ""]
    if summary.failed or summary.blocked:
        lines += [f"**Incomplete: {len(summary.failed)} jobs failed and {len(summary.blocked)} "
                  f"were blocked by them (see Jobs); the claims below lack their results.**",
                  ""]
    lines += setup_section(study, wall_s, total_wall_s, executor)
    lines += claims_section(r, rows)
    lines += [""] + readings_section(study, sweeps, trained_mechanism(r, heat))
    lines += [""] + headroom_section(r)
    lines += [""] + stability_section(r)
    lines += [""] + certificate_section(r)
    lines += [""] + text_section(root, study, f"figures/{FIGURES[7]}")
    lines += [""] + conditioned_section(root, study)
    lines += ["", "## Figures", ""] + [f"![{name}](figures/{name})" for name in FIGURES]
    lines += [""] + advisor_section(r)
    lines += [""] + videos_section(r)
    lines += [""] + differences_section(study)
    lines += [""] + jobs_section(root, summary)
    path = write_text(root / "REPORT.md", "\n".join(lines) + "\n")
    write_json(root / "claims.json", [c.__dict__ for c in rows])
    return path


def write_family_report(root: Path, study: Study, summary: RunSummary, wall_s: float,
                        family: str, total_wall_s: float | None = None) -> Path:
    """REPORT.md of a study run with ``--only-family``: that family's headroom and stability
    sections, and the jobs."""
    root = Path(root)
    r = Results(root, study)
    lines = [f"# avmc study — scale `{study.scale.name}`, the `{family}` family only", "",
             f"`avmc reproduce --scale {study.scale.name} --only-family {family}`: "
             f"{(total_wall_s or wall_s) / 60:.1f} min wall; seeds "
             f"{', '.join(map(str, study.scale.seeds))}, "
             f"{study.scale.steps} steps a training, {study.scale.eval_episodes} held-out "
             "episodes a seed. The rest of the study is not run here.", ""]
    lines += headroom_section(r, only=family)
    lines += [""] + stability_section(r)
    lines += [""] + jobs_section(root, summary)
    return write_text(root / "REPORT.md", "\n".join(lines) + "\n")


def _reading_text(name: str) -> str:
    settings = reading_settings(name)
    where = {"shared": "every node pulled to the target (eq. 1 as written)",
             "posture": "links 4 and 6 sprung to their start positions, E to the target",
             "ik": "links 4 and 6 sprung to an IK solution that reaches the target"}
    torque = {"total": "eq. 9 charges τ of eq. 4, gravity torque included",
              "task": "eq. 9 charges τ_task of eq. 3"}
    return f"{where[settings['node_reference']]}; {torque[settings['torque_term']]}"


def _stage_text(call: dict) -> str:
    weights = ", ".join(f"{k} {call['weights'][k]:.3f}" for k in call["labels"]) or "none"
    fallback = " — fell back to offline" if call["fallback"] else ""
    return f"stage {call['stage']}: λ {weights}{fallback}"
