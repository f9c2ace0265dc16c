"""How far a task text moves the best constant gains: eq. 9's optimum beside the shaped one.

For a Guidance (Stage 1's, read from the text), the *shaped optimum* is the constant action
that maximises the shaped return R^LLM (eq. 11) on training scenarios, searched by CMA-ES from
eq. 9's best-fixed gains within the Guidance's gain priors (:func:`avmc.experiments.tuning.
tune_fixed_gains`). Both are then played on held-out scenarios and scored under both rewards.
If the two optima coincide, no learner can show the text in its behaviour; if they differ, the
trained policy should sit near the shaped one (docs/advisor.md, "From text to behaviour").
"""

from __future__ import annotations

import numpy as np

from avmc.envs.reach import EnvConfig
from avmc.evaluation.evaluate import Evaluation, evaluate
from avmc.evaluation.fixed_gains import constant_policy, fixed_gain_action, load_fixed_gains
from avmc.llm.guidance import Guidance
from avmc.llm.shaping import episode_penalty

__all__ = ["OPTIMUM_KEYS", "diagnose_guidance", "mean_stiffness_e", "shaped_returns",
           "stage_one_start", "summary_rows"]

# the per-episode values a diagnosis keeps for each controller
OPTIMUM_KEYS = ("peak_force_n", "reach_time_s", "final_error_m", "success", "episode_return")


def shaped_returns(evaluation: Evaluation, guidance: Guidance, n_nodes: int) -> list[float]:
    """R^LLM (eq. 11) of each evaluated episode: its eq. 9 return less the shaping penalties."""
    return [float(trace.reward.sum() - episode_penalty(trace, guidance, n_nodes))
            for trace in evaluation.traces]


def mean_stiffness_e(evaluation: Evaluation, n_nodes: int) -> list[float]:
    """The mean Kp_E of each evaluated episode [N/m]."""
    return [float(np.nanmean(trace.gains[:, n_nodes - 1])) for trace in evaluation.traces]


def diagnose_guidance(guidance: Guidance, env: EnvConfig, trials: int, episodes_per_trial: int,
                      episodes: int, search_seed: int = 1, eval_seed: int = 0, log=None,
                      best_fixed: np.ndarray | None = None) -> dict:
    """eq. 9's best-fixed gains and the shaped optimum of ``guidance``, searched from them,
    each evaluated on ``episodes`` held-out scenarios: gains, per-episode metrics and returns
    under both rewards (``log``: the search's progress). ``best_fixed``: eq. 9's best constant
    action where the shipped one is not (another task family's, tuned)."""
    from avmc.experiments.tuning import tune_fixed_gains

    box = env.gain_box()
    best = best_fixed if best_fixed is not None else fixed_gain_action(
        load_fixed_gains(None, env.configuration, env.reading), box, "best-fixed")
    search = tune_fixed_gains(env, trials, search_seed, episodes_per_trial, guidance=guidance,
                              start=best, log=log)
    record: dict = {"guidance": guidance.model_dump(mode="json"), "search": {
        k: search[k] for k in ("train_mean_return", "trials", "episodes_per_trial", "seed",
                               "wall_time_s")}, "controllers": {}}
    for name, action in (("best-fixed", best), ("shaped-optimum", np.array(search["action"]))):
        result = evaluate(constant_policy(action), env, episodes, eval_seed)
        gains = box.to_gains(action)
        values = np.concatenate([gains.stiffness_n_per_m, gains.damping_n_s_per_m,
                                 gains.coordination])
        record["controllers"][name] = {
            "action": [float(a) for a in action],
            "gains": dict(zip(box.action_names(), values.tolist(), strict=True)),
            "summary": result.summary.to_dict(),
            "episodes": {k: result.values(k) for k in OPTIMUM_KEYS},
            "shaped_return": shaped_returns(result, guidance, env.n_nodes),
        }
    return record


def stage_one_start(record: dict, source: str) -> dict:
    """The shaped optimum of a :func:`diagnose_guidance` record as a refinement's Stage 1 start
    (``refine(searched=...)``; ``source``: where it was searched)."""
    optimum = record["controllers"]["shaped-optimum"]
    return {"action": optimum["action"], "gains": optimum["gains"], "source": source,
            "guidance": record["guidance"], **record["search"]}


def summary_rows(record: dict) -> list[str]:
    """A text table of a :func:`diagnose_guidance` record: each controller's gains and mean
    held-out metrics, eq. 9's return and the shaped one."""
    from avmc.evaluation.stats import Summary

    rows = ["controller       Kp_E (N/m)  Kd_E (N s/m)  peak F_rep (N)  reach (s)  "
            "final error (m)  success  eq. 9 return  shaped return"]
    for name, c in record["controllers"].items():
        mean = {k: Summary.of([float("nan") if v is None else v for v in values]).mean
                for k, values in c["episodes"].items()}
        rows.append(f"{name:<16} {c['gains']['Kp_E']:>10.0f}  {c['gains']['Kd_E']:>12.1f}  "
                    f"{mean['peak_force_n']:>14.1f}  {mean['reach_time_s']:>9.3f}  "
                    f"{mean['final_error_m']:>15.4f}  {mean['success']:>7.2f}  "
                    f"{mean['episode_return']:>12.2f}  "
                    f"{Summary.of(c['shaped_return']).text(digits=2)}")
    return rows
