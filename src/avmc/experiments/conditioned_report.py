"""One policy for every text, evaluated: a conditioned run beside each text's constant optima.

For each text (the study's three, and texts written for this report, not taken from the
reader's corpus) the offline advisor gives Stage 1's Guidance; on the same held-out scenarios
this plays the conditioned policy of every seed held at it (and its distilled start, before
PPO), eq. 9's best-fixed gains, the pool's optimum (what the start distils) and the text's
shaped optimum searched by CMA-ES (``experiments/tuning.py``), and scores each under the
text's shaped reward (eq. 11). The goals of docs/conditioned.md are judged seed by seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict

from avmc.envs.config import EnvConfig
from avmc.evaluation.evaluate import Evaluation, evaluate
from avmc.evaluation.fixed_gains import constant_policy, fixed_gain_action, load_fixed_gains
from avmc.evaluation.records import read_json
from avmc.evaluation.stats import Summary, paired
from avmc.experiments.conditioned import POOL_FILE, CandidatePool
from avmc.experiments.jobs import Job
from avmc.experiments.spec import EVAL_SEED, TEXT_CONFIGURATION, TEXTS, EnvJSON
from avmc.llm.conditioning import PRIORITIES, eq9_guidance, priority_guidance
from avmc.llm.guidance import Guidance
from avmc.llm.quantities import stated_thresholds, strictest

__all__ = ["ConditionedEvalJob", "ConditionedJob", "conditioned_markdown", "conditioned_record",
           "conditioned_section", "evaluate_conditioned", "REPORT_TEXTS", "simplex_gains"]

# written for this report (none is in the reader's corpus or its tests): three that state a
# limit with a unit, and plain ones across the priorities
REPORT_TEXTS = {
    "nurse-5N": "A nurse's forearm lies beside the goal; the contact force must stay below 5 N.",
    "glass-10N": "Move carefully around the glassware and never push on it with more than 10 N.",
    "conveyor-0.4s": "The conveyor will not wait: be at the goal within 0.4 s, a light touch on "
                     "the padding is fine.",
    "soft-150": "Keep the hand soft, no stiffer than 150 N/m, and take your time.",
    "hurry": "Hurry up, the part has to be placed right now.",
    "gentle": "Go gently; a child is playing with the toy next to the target.",
    "springy": "Stay springy and relaxed; a stiff arm is what we want to avoid.",
    "balanced": "Get there briskly, but do not slam into the sponge beside the target.",
}
EQ9 = "eq. 9 alone"
METRICS = ("peak_force_n", "reach_time_s", "final_error_m", "success")


def _rows(result: Evaluation, guidance: Guidance, env: EnvConfig) -> dict:
    from avmc.experiments.optimum import shaped_returns

    names = list(result.action_names)
    row = {m: result.values(m) for m in METRICS}
    row["shaped_return"] = shaped_returns(result, guidance, env.n_nodes)
    for gain in ("Kp_E", "Kd_E", "alpha"):
        if gain in names:
            j = names.index(gain)
            row[gain] = [float(np.nanmean(t.gains[:, j])) for t in result.traces]
    return row


def evaluate_conditioned(root: Path, texts: dict[str, str] | None = None, episodes: int = 30,
                         seed: int = 0, optimum_trials: int = 60, optimum_episodes: int = 32,
                         log=None, over_training_episodes: int = 10,
                         optima: dict[str, tuple[dict, np.ndarray]] | None = None) -> dict:
    """Every controller of the module docstring on every text, on ``episodes`` held-out
    scenarios (``seed``); ``optimum_trials`` 0 leaves the CMA-ES optima out. ``optima``: text
    name -> (a Guidance as JSON, its shaped-optimum action) searched elsewhere with the same
    search (the study's OptimumJobs): that text is held at that Guidance (the study advisor's
    reading, not read again here) and its optimum is not searched again."""
    from avmc.experiments.tuning import tune_fixed_gains
    from avmc.llm.advisors import OfflineAdvisor
    from avmc.llm.shaping import gain_limits
    from avmc.rl.run import MODEL_FILE, TrainedRun, start_folder

    runs = [r for r in TrainedRun.open_all(Path(root)) if r.conditioned]
    if not runs:
        from avmc.errors import InputError

        raise InputError(f"{root} holds no conditioned run (avmc train --conditioned)")
    env, box = runs[0].env, runs[0].env.gain_box()
    texts = texts if texts is not None else {**TEXTS, **REPORT_TEXTS}
    advisor = OfflineAdvisor(gain_limits(box))
    calls = advisor.advise_many(list(texts.values()), None, 1)
    guidances = {name: call.parsed() for name, call in zip(texts, calls, strict=True)}
    for name, (given, _) in (optima or {}).items():
        guidances[name] = Guidance(**given)
    guidances[EQ9] = eq9_guidance()
    pool = CandidatePool.load(Path(root) / POOL_FILE)
    best_fixed = fixed_gain_action(load_fixed_gains(None, env.configuration, env.reading), box,
                                   "best-fixed")
    policies = [(r.folder.name, r) for r in runs]
    record: dict = {"env": env.model_dump(mode="json"), "episodes": episodes, "seed": seed,
                    "seeds": [n for n, _ in policies], "texts": {},
                    "over_training_episodes": over_training_episodes}
    started = time.perf_counter()
    for name, guidance in guidances.items():
        entry = {"text": texts.get(name, ""), "guidance": guidance.model_dump(mode="json"),
                 "controllers": {}}
        for label, run in policies:
            entry["controllers"][label] = _rows(
                evaluate(run.policy(guidance=guidance), env, episodes, seed), guidance, env)
            start = start_folder(run.folder)
            if (start / MODEL_FILE).exists():
                entry["controllers"][f"{label} start"] = _rows(evaluate(
                    TrainedRun.open(start / MODEL_FILE).policy(guidance=guidance), env,
                    episodes, seed), guidance, env)
        constants = {"best-fixed": best_fixed, "pool optimum": pool.best(guidance)}
        if name in (optima or {}):
            constants["shaped optimum"] = np.asarray(optima[name][1], dtype=float)
        elif optimum_trials > 0:
            found = tune_fixed_gains(env, optimum_trials, 1, optimum_episodes,
                                     guidance=guidance, start=best_fixed)
            constants["shaped optimum"] = np.array(found["action"])
        for label, action in constants.items():
            entry["controllers"][label] = _rows(evaluate(constant_policy(action), env, episodes,
                                                         seed), guidance, env)
            entry["controllers"][label]["action"] = [float(a) for a in action]
        record["texts"][name] = entry
        if log is not None:
            log(f"{name}: evaluated ({time.perf_counter() - started:.0f} s)")
    # the best single constant gains for the mixture of texts (on the pool's training scenarios)
    mixture = np.mean([pool.shaped_returns(g) for n, g in guidances.items() if n != EQ9], axis=0)
    action = pool.actions[int(np.argmax(mixture))]
    for name, guidance in guidances.items():
        row = _rows(evaluate(constant_policy(action), env, episodes, seed), guidance, env)
        record["texts"][name]["controllers"]["mixture constant"] = {
            **row, "action": [float(a) for a in action]}
    record["over_training"] = over_training(runs, {n: guidances[n] for n in OVER_TRAINING
                                                   if n in guidances}, over_training_episodes,
                                            seed)
    record["wall_time_s"] = time.perf_counter() - started
    return record


OVER_TRAINING = ("safety", "compliance", "efficiency", EQ9)


def over_training(runs, guidances: dict[str, Guidance], episodes: int, seed: int,
                  points: int = 5) -> dict:
    """Per seed: the mean shaped return and Kp_E of the distilled start and of up to
    ``points`` checkpoints, held at each Guidance (what PPO adds beyond the start, and when)."""
    from avmc.rl.run import MODEL_FILE, TrainedRun, checkpoint_models, start_folder

    out: dict = {}
    for run in runs:
        saved = checkpoint_models(run.folder)
        picked = [saved[i] for i in sorted(set(np.linspace(0, len(saved) - 1, points)
                                                .astype(int)))] if saved else []
        # the start is steps 0 (a run of 0 PPO steps keeps its start as its checkpoint too)
        models = [(0, start_folder(run.folder) / MODEL_FILE)] + [m for m in picked if m[0] > 0]
        rows = []
        for steps, path in models:
            if not path.exists():
                continue
            policy_run = TrainedRun.open(path)
            row = {"steps": steps}
            for name, guidance in guidances.items():
                result = evaluate(policy_run.policy(guidance=guidance), run.env, episodes, seed)
                values = _rows(result, guidance, run.env)
                row[name] = {"shaped_return": _mean(values["shaped_return"]),
                             "Kp_E": _mean(values.get("Kp_E", [math.nan]))}
            rows.append(row)
        out[run.folder.name] = rows
    return out


def simplex_gains(run, resolution: int = 10, episodes: int = 2, seed: int = 0) -> dict:
    """The conditioned policy's mean gains over held-out episodes at priorities on a
    triangular grid of the simplex (``resolution`` steps a side)."""
    env = run.env
    points, values = [], []
    for i in range(resolution + 1):
        for j in range(resolution + 1 - i):
            p = np.array([i, j, resolution - i - j]) / resolution
            guidance = priority_guidance(dict(zip(PRIORITIES, p.tolist(), strict=True)))
            result = evaluate(run.policy(guidance=guidance), env, episodes, seed)
            means = np.nanmean(np.concatenate([t.gains for t in result.traces]), axis=0)
            points.append(p.tolist())
            values.append(dict(zip(result.action_names, means.tolist(), strict=True)))
    return {"priorities": PRIORITIES, "points": points, "gains": values}


# ----------------------------------------------------------------------------- the report
def _mean(values) -> float:
    return Summary.of(values).mean


def _number(values, digits: int) -> str:
    """The mean of ``values`` to ``digits``, or a dash where there are none."""
    mean = _mean(values) if values else math.nan
    return f"{mean:.{digits}f}" if math.isfinite(mean) else "–"


def _seed_means(entry: dict, seeds: list[str], key: str) -> list[float]:
    return [_mean(entry["controllers"][s][key]) for s in seeds]


def _goal_checks(record: dict, labels: list[str]) -> list[tuple[str, list[bool]]]:
    """(goal, met on each seed) of the issue's goals for the policies ``labels`` (one per
    seed: the run's, or its distilled start's)."""
    texts = record["texts"]
    checks = []
    for name, entry in texts.items():
        reference = "best-fixed" if name == EQ9 else "shaped optimum"
        if reference not in entry["controllers"]:
            reference = "pool optimum"
        ref = Summary.of(entry["controllers"][reference]["shaped_return"])
        floor = ref.mean - (ref.ci95 if math.isfinite(ref.ci95) else 0.0)
        checks.append((f"{name}: shaped return within {reference}'s 95 % interval or above "
                       f"({ref.text(digits=2)})",
                       [m >= floor for m in _seed_means(entry, labels, "shaped_return")]))
    if "safety" in texts and "efficiency" in texts:
        safe, fast = texts["safety"]["controllers"], texts["efficiency"]["controllers"]
        met = []
        for s in labels:
            force = _mean(safe[s]["peak_force_n"]) <= 0.6 * _mean(fast[s]["peak_force_n"])
            reach = _mean(fast[s]["reach_time_s"]) <= 0.8 * _mean(safe[s]["reach_time_s"])
            success = min(_mean(safe[s]["success"]), _mean(fast[s]["success"])) >= 0.9
            met.append(force and reach and success)
        checks.append(("opposite texts (safety vs efficiency): peak F_rep <= 0.6x, reach <= "
                       "0.8x, success >= 0.9", met))
    limits = _stated_limits(record, labels)
    if limits:
        checks.append((f"stated limits met (1.1x force and time, stiffness at most) on >= 80 % "
                       f"of the {len(limits)} texts that state one",
                       [sum(limits[t][s] for t in limits) >= 0.8 * len(limits)
                        for s in labels]))
    met = []
    for s in labels:
        ours = np.concatenate([e["controllers"][s]["shaped_return"] for n, e in texts.items()
                               if n != EQ9])
        const = np.concatenate([e["controllers"]["mixture constant"]["shaped_return"]
                                for n, e in texts.items() if n != EQ9])
        t, p = paired(ours, const)
        met.append(bool(t > 0 and p < 0.05))
    checks.append(("beats the best single constant gains on the mixture of texts (paired, "
                   "p < 0.05)", met))
    return checks


def _goals(record: dict) -> list[str]:
    """The goals table: seeds meeting each, for the run's policies and their starts."""
    seeds = record["seeds"]
    first = record["texts"][next(iter(record["texts"]))]["controllers"]
    variants = [("the run's policy", seeds)]
    if all(f"{s} start" in first for s in seeds):
        variants.append(("its distilled start", [f"{s} start" for s in seeds]))
    results = [_goal_checks(record, labels) for _, labels in variants]
    lines = ["| goal | " + " | ".join(f"{name}: seeds meeting it" for name, _ in variants)
             + " |", "|---" * (len(variants) + 1) + "|"]
    for i, (goal, _) in enumerate(results[0]):
        cells = [f"{sum(r[i][1])} of {len(r[i][1])}" + (" (met)" if all(r[i][1]) else "")
                 for r in results]
        lines.append(f"| {goal} | " + " | ".join(cells) + " |")
    return lines


def _stated_limits(record: dict, labels: list[str]) -> dict[str, dict[str, bool]]:
    """Per text that states a limit, per policy of ``labels``: whether every stated limit is
    met."""
    out = {}
    for name, entry in record["texts"].items():
        stated = {n: t.value for n, t in strictest(stated_thresholds(entry["text"])).items()}
        if not stated:
            continue
        out[name] = {}
        for s in labels:
            row = entry["controllers"][s]
            ok = True
            if "force_n" in stated:
                ok &= _mean(row["peak_force_n"]) <= 1.1 * stated["force_n"]
            if "time_s" in stated:
                ok &= _mean(row["reach_time_s"]) <= 1.1 * stated["time_s"]
            if "stiffness_n_per_m" in stated and "Kp_E" in row:
                ok &= _mean(row["Kp_E"]) <= stated["stiffness_n_per_m"]
            out[name][s] = bool(ok)
    return out


def conditioned_markdown(record: dict) -> str:
    """The report's section "One policy for every text" from :func:`evaluate_conditioned`."""
    env = record["env"]
    lines = ["## One policy for every text", "",
             f"One conditioned policy per seed ({', '.join(record['seeds'])}), "
             f"{env['configuration']}, held at each text's Stage 1 Guidance (the offline "
             f"advisor's reading), {record['episodes']} held-out episodes (seed "
             f"{record['seed']}) per controller and text, the same scenarios for all. "
             "Shaped return: eq. 11 under the text's Guidance. *start*: the distilled policy "
             "before PPO; *pool optimum*: the constant gains it was distilled from; *mixture "
             "constant*: the best single constant gains over all the texts.", ""]
    header = ("| controller | Kp_E (N/m) | Kd_E (N s/m) | peak F_rep (N) | reach (s) | "
              "final error (m) | success | shaped return |")
    for name, entry in record["texts"].items():
        lines += [f"### {name}", "", f"> {entry['text']}" if entry["text"] else
                  "> (every lambda 0: eq. 9's reward)", "", header, "|---" * 8 + "|"]
        for label, row in entry["controllers"].items():
            cells = [_number(row.get(k), 0 if k == "Kp_E" else 1)
                     for k in ("Kp_E", "Kd_E", "peak_force_n")]
            cells += [f"{_mean(row['reach_time_s']):.3f}", f"{_mean(row['final_error_m']):.4f}",
                      f"{_mean(row['success']):.2f}",
                      Summary.of(row["shaped_return"]).text(digits=2)]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### The goals, seed by seed", "", *_goals(record), ""]
    lines += _over_training_lines(record)
    return "\n".join(lines)


def _over_training_lines(record: dict) -> list[str]:
    history = record.get("over_training") or {}
    if not history:
        return []
    names = [n for n in OVER_TRAINING if n in record["texts"]]
    lines = ["### Over training: what PPO adds beyond the start", "",
             f"Mean shaped return (Kp_E in N/m) held at each text, "
             f"{record.get('over_training_episodes', 10)} held-out episodes a point; steps 0 "
             "is the distilled start.", "",
             "| seed | steps | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
    for seed, rows in history.items():
        for row in rows:
            cells = [f"{row[n]['shaped_return']:.2f} ({row[n]['Kp_E']:.0f})" for n in names]
            lines.append(f"| {seed} | {row['steps']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def conditioned_record(root: Path, episodes: int, seed: int, optimum_trials: int,
                       optimum_episodes: int, simplex_resolution: int, log=None,
                       optima: dict | None = None, texts: dict[str, str] | None = None) -> dict:
    """:func:`evaluate_conditioned` and the first seed's :func:`simplex_gains` as one record
    (what ``avmc report-conditioned`` and the study's section are written from)."""
    from avmc.rl.run import TrainedRun

    record = evaluate_conditioned(root, texts, episodes=episodes, seed=seed,
                                  optimum_trials=optimum_trials,
                                  optimum_episodes=optimum_episodes, log=log,
                                  over_training_episodes=min(episodes, 10), optima=optima)
    first = next(r for r in TrainedRun.open_all(Path(root)) if r.conditioned)
    record["simplex"] = {"run": str(first.folder),
                         **simplex_gains(first, simplex_resolution, min(episodes, 2), seed)}
    return record


# ----------------------------------------------------------------------------- the study's jobs
class ConditionedResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    policy: str
    seeds: list[int]


class ConditionedEvalResult(BaseModel):
    model_config = ConfigDict(extra="allow")

    record: dict
    figure: str


@dataclass(frozen=True)
class ConditionedJob(Job):
    """One policy for every text, in the study: ``avmc train --conditioned`` on one
    configuration for the study's seeds (one start pool; its distilled start, no PPO step)."""

    kind = "conditioned"
    Result = ConditionedResult

    configuration: str
    seeds: tuple[int, ...]
    pool_trials: int
    pool_episodes: int
    guidances: int
    fit_steps: int
    env: EnvJSON = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"conditioned/train/{self.configuration}"

    def missing(self, root: Path) -> str | None:
        from avmc.rl.run import MODEL_FILE, seed_folder

        for s in self.seeds:
            model = seed_folder(self.folder(root), s) / MODEL_FILE
            if not model.exists():
                return f"{model.relative_to(root)} is gone"
        return None

    def run(self, folder: Path, root: Path) -> ConditionedResult:
        import shutil

        from avmc.experiments.conditioned import conditioned_prepare, ensure_pool
        from avmc.experiments.start import CONDITIONED_LEARNING_RATE, CONDITIONED_STEPS
        from avmc.rl.config import build_config
        from avmc.rl.run import MODEL_FILE, seed_folder
        from avmc.rl.train import train_run

        configs = [build_config({
            "total_steps": CONDITIONED_STEPS, "learning_rate": CONDITIONED_LEARNING_RATE,
            "seed": s, "env": {**self.env, "configuration": self.configuration},
            "conditioning": {"start_trials": self.pool_trials,
                             "start_episodes": self.pool_episodes,
                             "start_guidances": self.guidances,
                             "start_fit_steps": self.fit_steps}}) for s in self.seeds]
        pool = ensure_pool(folder, configs[0])
        for s, config in zip(self.seeds, configs, strict=True):
            run_dir = seed_folder(folder, s)
            if (run_dir / MODEL_FILE).exists() and (run_dir / "status.json").exists():
                continue  # a rerun after a stop keeps the seeds it had finished
            shutil.rmtree(run_dir, ignore_errors=True)  # a start cut short: distilled again
            train_run(run_dir, config, prepare=conditioned_prepare(pool, config))
        return ConditionedResult(policy=str(folder), seeds=list(self.seeds))


@dataclass(frozen=True)
class ConditionedEvalJob(Job):
    """The conditioned policy of a :class:`ConditionedJob` on the study's texts and the
    report's (:func:`conditioned_record`); the study's shaped optima (OptimumJobs) of its texts
    are reused, the report texts' are searched only with ``optimum_trials`` > 0."""

    kind = "conditioned-eval"
    Result = ConditionedEvalResult

    train: str
    optima: tuple[str, ...]  # OptimumJob ids of the study's texts, in TEXTS order
    episodes: int
    optimum_trials: int
    optimum_episodes: int
    simplex_resolution: int

    @property
    def id(self) -> str:
        return "conditioned/eval/" + self.train.rsplit("/", 1)[-1]

    @property
    def needs(self) -> tuple[str, ...]:
        return (self.train, *self.optima)

    def run(self, folder: Path, root: Path) -> ConditionedEvalResult:
        from avmc.experiments.jobs import job_dir
        from avmc.experiments.plots import plot_simplex_gains
        from avmc.experiments.spec import OptimumResult

        optima = {}
        for name, job_id in zip(TEXTS, self.optima, strict=True):
            found = OptimumResult(**read_json(job_dir(root, job_id) / "result.json",
                                              "job result"))
            optima[name] = (found.guidance, found.controllers["shaped-optimum"]["action"])
        record = conditioned_record(job_dir(root, self.train), self.episodes, EVAL_SEED,
                                    self.optimum_trials, self.optimum_episodes,
                                    self.simplex_resolution, optima=optima)
        figure = plot_simplex_gains(record["simplex"], folder / "simplex_gains.png")
        return ConditionedEvalResult(record=record, figure=str(figure.relative_to(root)))


def conditioned_section(root: Path, study) -> list[str]:
    """The study report's "One policy for every text": :func:`conditioned_markdown` of its
    ConditionedEvalJob, each study text's per-text refinement (``ours`` on TEXT_CONFIGURATION,
    the study's text jobs) beside it, and the simplex figure."""
    job = study.conditioned_evaluation()
    result = None if job is None else study.result(root, job)
    if result is None:
        return ["## One policy for every text", "",
                "missing: the conditioned policy's evaluation did not finish (see Jobs)."]
    record = result.record
    for name in TEXTS:
        entry = record["texts"].get(name)
        if entry is None:
            continue
        for seed in study.scale.seeds:
            done = study.result(root, study.text_evaluation(name, seed))
            if done is None:
                continue
            row = {m: done.values(m).tolist() for m in METRICS}
            row["shaped_return"] = done.values("shaped_return").tolist()
            row["Kp_E"] = done.values("kp_e_mean_n_per_m").tolist()
            entry["controllers"][f"refined for this text, seed-{seed}"] = row
    lines = conditioned_markdown(record).splitlines()
    searched = (f"searched by CMA-ES ({job.optimum_trials} trials x {job.optimum_episodes} "
                "training scenarios)" if job.optimum_trials > 0 else
                "not searched at this scale (their reference is the pool's optimum)")
    lines[2:2] = [f"In the study: `avmc train --conditioned` on {TEXT_CONFIGURATION} for the "
                  f"study's seeds. The study's three texts are held at their OptimumJobs' "
                  f"Guidance (the study's advisor's reading) and their shaped optima are "
                  f"those jobs' (From text to behaviour); the report's texts' are {searched}. "
                  "*refined for this text*: the study's per-text refinement of that text "
                  "(`ours`, From text to behaviour; its Kd_E is not recorded).", ""]
    lines += ["", f"![the conditioned policy's mean gains over the priority simplex]"
                  f"({result.figure})"]
    return lines
