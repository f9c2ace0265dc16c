"""LLM-guided refinement (docs/advisor.md): Stage 1 trains with the Guidance from the task
description alone; the advisor reads each stage's feedback and returns the next stage's Guidance.

Stages warm-start from the previous stage's policy and share the step budget, so a refined run
costs the same environment steps as a conventional one. Stage 1's policy starts at the *shaped
optimum* (``start="shaped-optimum"``, the default): the best constant gains under Stage 1's
shaped reward R^LLM (eq. 11), found by CMA-ES from the config's own start (best-fixed by
default) within the Guidance's gain priors, on training scenarios. This is our reading of the
paper's "structured priors": the text moves the start of learning, not only its reward, since
PPO from a start does not travel far in this budget (docs/advisor.md, "From text to
behaviour"). ``start="config"`` starts where the training config says. A refinement folder
holds::

    refinement.json    what decides the refinement (task, stages, advisor, training config)
    start.json         the shaped optimum Stage 1 starts at (its search and gains)
    refine.json        per stage: steps, Guidance, advisor backend/fallback, held-out metrics
    llm/stage-<s>.json the advisor call that produced stage s's Guidance (prompt, answer, ...)
    stage-<s>/         a training run folder (see avmc.rl.train), plus evaluation/ (metrics.json,
                       traces.npz: the error-vs-time traces of the paper's Fig. 3)

Rerunning into the same folder continues it: finished stages are not retrained, recorded advisor
calls are reused, an unfinished stage resumes from its last checkpoint. A folder made with another
task, advisor, stage count or training config is refused before any work, naming what differs.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from avmc.envs.reach import EnvConfig
from avmc.errors import InputError
from avmc.evaluation.evaluate import Evaluation, evaluate
from avmc.evaluation.records import (
    clip,
    differences,
    folder_lock,
    read_json,
    read_record,
    write_json,
)
from avmc.experiments.start import DEFAULT_START, START_MODES, StageStart
from avmc.llm.advisors import Advisor, AdvisorCall
from avmc.llm.feedback import Feedback, curve_checkpoints, evaluation_feedback
from avmc.llm.guidance import Guidance, GuidanceError
from avmc.rl.config import TrainConfig, initial_action
from avmc.rl.run import TrainedRun, stage_folder, stage_folders
from avmc.rl.train import train_run

__all__ = ["feedback_of_run", "refine", "stage_budgets", "StageResult", "StageStart",
           "START_MODES"]

@dataclass(frozen=True)
class StageResult:
    stage: int
    steps: int
    call: AdvisorCall
    evaluation: Evaluation


def stage_budgets(total_steps: int, stages: int, rollout_steps: int) -> list[int]:
    """Steps per stage: whole rollouts, at least one a stage (rl/config.py's rule for every
    budget, :func:`~avmc.rl.config.whole_rollouts`)."""
    from avmc.rl.config import whole_rollouts

    return whole_rollouts(total_steps, rollout_steps, stages)


def _advise(advisor: Advisor, record: Path, task: str, feedback: Feedback | None,
            stage: int) -> AdvisorCall:
    if record.exists():  # a rerun reuses the recorded call, if it is one
        try:
            recorded = AdvisorCall(**read_json(record, "advisor record"))
            recorded.parsed()
            return recorded
        except (InputError, TypeError, ValueError, GuidanceError) as err:
            why = clip(str(err).splitlines()[0], 120)
            print(f"{record} is not a usable advisor record ({why}): the advisor is asked again",
                  file=sys.stderr)
    call = advisor.advise(task, feedback, stage)
    call.save(record)
    return call


def _check_identity(out: Path, spec: dict) -> None:
    """Refuse a folder that holds a refinement made with other settings; record ours."""
    path = out / "refinement.json"
    if path.exists():
        changed = differences(read_record(path, "refinement record"), spec)
        if changed:
            raise InputError(f"{out} holds a refinement made with other settings "
                             f"({'; '.join(changed[:4])}); refine into another --out")
        return
    if stage_folders(out) or (out / "llm").exists():
        raise InputError(f"{out} holds stages of an unrecorded refinement; refine into "
                         f"another --out")
    write_json(path, spec)


def refine(out: Path, config: TrainConfig, stages: int, task: str, advisor: Advisor,
           eval_episodes: int = 30, eval_seed: int = 0, log=print,
           start: StageStart = DEFAULT_START, searched: dict | None = None
           ) -> list[StageResult]:
    """Run (or continue) a refinement in ``out``; returns each stage's result.

    ``searched``: a shaped optimum found elsewhere (a :func:`shaped_optimum` record with its
    ``guidance``; the study's OptimumJob), taken as Stage 1's start instead of a new search when
    its Guidance is Stage 1's, so refinements that share a text and a scene search once."""
    out = Path(out)
    budgets = stage_budgets(config.total_steps, stages, config.rollout_steps)
    spec = {"task": task, "stages": stages, "advisor": advisor.describe(),
            "config": config.model_dump(mode="json"), "eval_episodes": eval_episodes,
            "eval_seed": eval_seed}
    if start != StageStart("config"):  # folders made before the start existed stay valid
        spec["start"] = {k: v for k, v in asdict(start).items() if v is not None}
    with folder_lock(out, "refinement folder"):
        _check_identity(out, spec)
        return _refine_locked(out, config, budgets, task, advisor, eval_episodes, eval_seed,
                              log, start, searched)


def shaped_optimum(config: TrainConfig, guidance: Guidance, start: StageStart) -> dict:
    """The best constant gains under ``guidance``'s shaped reward (eq. 11), searched from the
    config's own start within the Guidance's gain priors, on training scenarios of the config's
    seed (never the held-out ones)."""
    from avmc.experiments.tuning import tune_fixed_gains

    first = initial_action(config)
    if first is None:
        first = np.zeros(config.env.gain_box().action_dim)
    record = tune_fixed_gains(config.env, start.trials, config.seed, start.episodes,
                              guidance=guidance, start=first)
    return {**record, "guidance": guidance.model_dump(mode="json")}


def _same_guidance(record: dict | None, guidance: Guidance) -> bool:
    try:
        return (record is not None and Guidance.model_validate(record["guidance"])
                .model_dump(mode="json") == guidance.model_dump(mode="json"))
    except (KeyError, TypeError, ValueError):
        return False


def _stage_one_config(out: Path, config: TrainConfig, guidance: Guidance, start: StageStart,
                      log, searched: dict | None = None) -> tuple[TrainConfig, dict | None]:
    """Stage 1's config with its start, and the start's record (``start.json``, reused; else
    ``searched`` if it was searched under this Guidance; else a new search)."""
    if start.mode == "config":
        return config, None
    if start.mode == "conditioned":  # the policy reads each stage's Guidance
        log(f"stage 1 starts at the conditioned policy {start.policy}, held at its Guidance")
        return config, {"mode": "conditioned", "policy": start.policy}
    path = out / "start.json"
    if path.exists():
        record = read_record(path, "shaped-optimum record",
                             required={"action": list, "gains": dict, "train_mean_return": float,
                                       "trials": int})
    else:
        if _same_guidance(searched, guidance):
            record = searched
        else:
            if searched is not None:
                log("the given shaped optimum was searched under another Guidance: searching")
            record = shaped_optimum(config, guidance, start)
        write_json(path, record)
    gains = ", ".join(f"{k} {v:.3g}" for k, v in record["gains"].items())
    log(f"stage 1 starts at the shaped optimum: {gains} (train shaped return "
        f"{record['train_mean_return']:.2f}, {record['trials']} trials)")
    return config.model_copy(update={"initial_action": tuple(record["action"])}), record


def _refine_locked(out: Path, config: TrainConfig, budgets: list[int], task: str,
                   advisor: Advisor, eval_episodes: int, eval_seed: int,
                   log, start: StageStart, searched: dict | None = None) -> list[StageResult]:
    stages = len(budgets)
    n_nodes = config.env.n_nodes
    results: list[StageResult] = []
    feedback: Feedback | None = None
    previous_dir: Path | None = None
    start_record: dict | None = None
    for stage, steps in enumerate(budgets, start=1):
        call = _advise(advisor, out / "llm" / f"stage-{stage}.json", task, feedback, stage)
        guidance = call.parsed()
        how = "fallback to offline" if call.fallback else call.backend
        log(f"stage {stage}/{stages}: {steps} steps, labels {guidance.present() or 'none'} "
            f"({how}{', cached' if call.cache_hit else ''})")
        stage_dir = stage_folder(out, stage)
        base = config
        if stage == 1:
            base, start_record = _stage_one_config(out, config, guidance, start, log, searched)
        stage_config = base.model_copy(update={"total_steps": steps, "guidance": guidance,
                                               "seed": config.seed + stage - 1,
                                               "observe_guidance": start.mode == "conditioned"})
        if stage < stages:  # only the last stage's critic is certified: no fit before it
            stage_config = stage_config.model_copy(update={"lyapunov": (
                stage_config.lyapunov.model_copy(update={"certificate_episodes": 0}))})
        if stage == 1 and start.mode == "conditioned":
            previous_dir = Path(start.policy)
        unfinished = (stage_dir / "status.json").exists()
        train_run(stage_dir, stage_config, resume=unfinished,
                  warm_start=previous_dir if not unfinished else None,
                  label=f"{config.algo} {config.env.configuration} seed {config.seed} "
                        f"stage {stage}/{stages}")
        evaluation = evaluate(TrainedRun.open(stage_dir).policy(), config.env, eval_episodes,
                              eval_seed)
        evaluation.save(stage_dir / "evaluation", {"stage": stage, "guidance":
                                                   guidance.model_dump(mode="json")})
        results.append(StageResult(stage, steps, call, evaluation))
        s = evaluation.summary
        log(f"stage {stage}: final error {s.final_error_m.mean:.4f} m, reach time "
            f"{s.reach_time_s.mean:.3f} s, peak F_rep {s.peak_force_n.mean:.1f} N, "
            f"oscillations {s.oscillation_count.mean:.1f}")
        feedback = Feedback(stage, curve_checkpoints(stage_dir),
                            evaluation_feedback(evaluation, guidance, n_nodes),
                            previous=guidance)
        previous_dir = stage_dir
    _write_summary(out, task, results, start_record)
    return results


def _write_summary(out: Path, task: str, results: list[StageResult],
                   start: dict | None = None) -> None:
    keys = ("final_error_m", "reach_time_s", "success_rate", "peak_force_n", "oscillation_count",
            "return")
    record = {"task": task, "stages": [{
        "stage": r.stage,
        "steps": r.steps,
        "guidance": r.call.guidance,
        "advisor": {"backend": r.call.backend, "model": r.call.model,
                    "fallback": r.call.fallback, "cache_hit": r.call.cache_hit,
                    "notes": r.call.notes, "errors": r.call.errors},
        "evaluation": {k: r.evaluation.summary.to_dict()[k] for k in keys},
    } for r in results]}
    if start is not None and start.get("mode") == "conditioned":
        record["start"] = start
    elif start is not None:
        record["start"] = {"mode": "shaped-optimum", "action": start["action"],
                           "gains": start["gains"],
                           "train_shaped_return": start["train_mean_return"]}
    write_json(out / "refine.json", record)


def feedback_of_run(run: Path, episodes: int, seed: int) -> tuple[Feedback, EnvConfig]:
    """(Feedback, EnvConfig) of a finished training run, from a fresh held-out evaluation
    (what ``avmc advise --feedback`` judges)."""
    trained = TrainedRun.open(run)
    env = trained.env
    guidance = trained.guidance or Guidance()
    evaluation = evaluate(trained.policy(), env, episodes, seed)
    feedback = Feedback(trained.stage, curve_checkpoints(run),
                        evaluation_feedback(evaluation, guidance, env.n_nodes),
                        previous=guidance)
    return feedback, env
