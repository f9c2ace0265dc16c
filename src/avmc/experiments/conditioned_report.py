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
from pathlib import Path

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.evaluation.evaluate import Evaluation, evaluate
from avmc.evaluation.fixed_gains import constant_policy, fixed_gain_action, load_fixed_gains
from avmc.evaluation.stats import Summary, paired
from avmc.experiments.conditioned import POOL_FILE, CandidatePool
from avmc.experiments.spec import TEXTS
from avmc.llm.conditioning import PRIORITIES, eq9_guidance, priority_guidance
from avmc.llm.guidance import Guidance
from avmc.llm.quantities import stated_thresholds, strictest

__all__ = ["conditioned_markdown", "evaluate_conditioned", "REPORT_TEXTS", "simplex_gains"]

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
                         log=None) -> dict:
    """Every controller of the module docstring on every text, on ``episodes`` held-out
    scenarios (``seed``); ``optimum_trials`` 0 leaves the CMA-ES optima out."""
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
    guidances[EQ9] = eq9_guidance()
    pool = CandidatePool.load(Path(root) / POOL_FILE)
    best_fixed = fixed_gain_action(load_fixed_gains(None, env.configuration, env.reading), box,
                                   "best-fixed")
    policies = [(r.folder.name, r) for r in runs]
    record: dict = {"env": env.model_dump(mode="json"), "episodes": episodes, "seed": seed,
                    "seeds": [n for n, _ in policies], "texts": {}}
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
        if optimum_trials > 0:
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
    record["wall_time_s"] = time.perf_counter() - started
    return record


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


def _seed_means(entry: dict, seeds: list[str], key: str) -> list[float]:
    return [_mean(entry["controllers"][s][key]) for s in seeds]


def _goals(record: dict) -> list[str]:
    seeds, texts = record["seeds"], record["texts"]
    lines = ["| goal | seeds meeting it | verdict |", "|---|---|---|"]

    def line(goal: str, met: list[bool]) -> None:
        lines.append(f"| {goal} | {sum(met)} of {len(met)} | "
                     f"{'met' if all(met) else 'not met'} |")

    for name, entry in texts.items():
        reference = "best-fixed" if name == EQ9 else "shaped optimum"
        if reference not in entry["controllers"]:
            reference = "pool optimum"
        ref = Summary.of(entry["controllers"][reference]["shaped_return"])
        floor = ref.mean - (ref.ci95 if math.isfinite(ref.ci95) else 0.0)
        line(f"{name}: shaped return within {reference}'s 95 % interval or above "
             f"({ref.text(digits=2)})",
             [m >= floor for m in _seed_means(entry, seeds, "shaped_return")])
    if "safety" in texts and "efficiency" in texts:
        safe, fast = texts["safety"], texts["efficiency"]
        met = []
        for s in seeds:
            force = _mean(safe["controllers"][s]["peak_force_n"]) <= 0.6 * _mean(
                fast["controllers"][s]["peak_force_n"])
            reach = _mean(fast["controllers"][s]["reach_time_s"]) <= 0.8 * _mean(
                safe["controllers"][s]["reach_time_s"])
            success = min(_mean(safe["controllers"][s]["success"]),
                          _mean(fast["controllers"][s]["success"])) >= 0.9
            met.append(force and reach and success)
        line("opposite texts (safety vs efficiency): peak F_rep <= 0.6x, reach <= 0.8x, "
             "success >= 0.9", met)
    limits = _stated_limits(record)
    if limits:
        met = [sum(ok for ok in per_seed.values()) >= 0.8 * len(per_seed)
               for per_seed in ({t: limits[t][s] for t in limits} for s in seeds)]
        line(f"stated limits met (1.1x force and time, stiffness at most) on >= 80 % of the "
             f"{len(limits)} texts that state one", met)
    met = []
    for s in seeds:
        ours = np.concatenate([e["controllers"][s]["shaped_return"] for n, e in texts.items()
                               if n != EQ9])
        const = np.concatenate([e["controllers"]["mixture constant"]["shaped_return"]
                                for n, e in texts.items() if n != EQ9])
        t, p = paired(ours, const)
        met.append(bool(t > 0 and p < 0.05))
    line("beats the best single constant gains on the mixture of texts (paired, p < 0.05)", met)
    return lines


def _stated_limits(record: dict) -> dict[str, dict[str, bool]]:
    """Per text that states a limit, per seed: whether every stated limit is met."""
    out = {}
    for name, entry in record["texts"].items():
        stated = {n: t.value for n, t in strictest(stated_thresholds(entry["text"])).items()}
        if not stated:
            continue
        out[name] = {}
        for s in record["seeds"]:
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
            cells = [f"{_mean(row.get(k, [])):.0f}" if k == "Kp_E" else
                     f"{_mean(row.get(k, [])):.1f}" for k in ("Kp_E", "Kd_E", "peak_force_n")]
            cells += [f"{_mean(row['reach_time_s']):.3f}", f"{_mean(row['final_error_m']):.4f}",
                      f"{_mean(row['success']):.2f}",
                      Summary.of(row["shaped_return"]).text(digits=2)]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### The goals, seed by seed", "", *_goals(record), ""]
    return "\n".join(lines)
