"""The report's stability section of a task family where adapting can go wrong (``dynamic``):
per controller and per seed, how often episodes went unstable, how far and how often the arm
overshot and rang, how long it took to settle after the last target change, and the energy
along the trajectory (the certificate checks' *along* rate); then the issue's test of the
Lyapunov constraint (Lyapunov PPO against PPO, seed by seed) and the paper's
complementary-benefits claims judged in the family.

An episode *rings* with at least RING_COUNT reversals of its error rate (metrics.py counts them
within each target's segment, none across a jump); *unsettled*: not within 5 cm of the last
target at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avmc.evaluation.stats import Summary, welch
from avmc.experiments.claims import fmt
from avmc.experiments.results import Results, pooled
from avmc.experiments.spec import FAMILIES, FAMILY_METHODS, EvalResult
from avmc.experiments.study import CertifyJob
from avmc.experiments.verdicts import compare

__all__ = ["RING_COUNT", "StabilityRow", "stability_rows", "stability_section"]

RING_COUNT = 5


@dataclass(frozen=True)
class StabilityRow:
    label: str
    result: EvalResult
    seed: int | None = None  # None: pooled over the seeds, or a baseline
    along_rate: float = math.nan  # strict energy along the rollouts, in-region steps
    learned_rate: float = math.nan  # the learned critic's eq. 7 on in-region rollout steps

    def mean(self, key: str) -> float:
        values = self.result.values(key)
        return float(np.nanmean(values)) if np.isfinite(values).any() else math.nan

    def share(self, flags) -> float:
        return float(np.mean(flags)) if len(flags) else math.nan

    @property
    def rings(self) -> float:
        return self.share(self.result.values("oscillation_count") >= RING_COUNT)

    @property
    def unsettled(self) -> float:
        return self.share(~np.isfinite(self.result.values("settling_time_s")))


def _certificate_rates(r: Results, family: str, method: str, seed: int) -> tuple[float, float]:
    job = r.study.family_train(family, method, seed)
    certified = r.result(CertifyJob(job.id, 0, 0))
    if certified is None:
        return math.nan, math.nan
    rates = {c: certified.candidates.get(c, {}) for c in ("strict", "learned")}
    along = rates["strict"].get("rollout_rate_along")
    learned = rates["learned"].get("rollout_rate")
    return (math.nan if along is None else float(along),
            math.nan if learned is None else float(learned))


def stability_rows(r: Results, family: str) -> list[StabilityRow]:
    """The paper's best-fixed and the family's constant gains in the family, then each trained
    method per seed and pooled (missing jobs left out)."""
    study, rows = r.study, []
    nominal = r.result(study.family_baseline(family))
    if nominal is not None:
        rows.append(StabilityRow("paper's best-fixed", nominal))
    constant = r.result(study.schedule(family, "constant"))
    if constant is not None:
        rows.append(StabilityRow("family's constant gains", constant))
    for method in FAMILY_METHODS:
        jobs = study.family_evaluations(family, method)
        parts = []
        for seed, job in zip(study.scale.seeds, jobs, strict=False):
            result = r.result(job)
            if result is None:
                continue
            parts.append(result)
            rows.append(StabilityRow(f"`{method}`", result, seed,
                                     *_certificate_rates(r, family, method, seed)))
        if len(parts) > 1:
            rows.append(StabilityRow(f"`{method}` (pooled)", pooled(parts)))
    return rows


def _lyapunov_verdict(rows: list[StabilityRow]) -> str:
    """The issue's goal: Lyapunov PPO unstable in 0 % of episodes, lower overshoot and
    oscillation than PPO on every seed, at a return within PPO's 95 % interval or above."""
    ppo = {row.seed: row for row in rows if row.label == "`ppo`"}
    lyap = {row.seed: row for row in rows if row.label == "`lyapunov`"}
    seeds = sorted(set(ppo) & set(lyap))
    if not seeds:
        return "Lyapunov PPO against PPO: not run"
    lower = {key: sum(lyap[s].mean(key) < ppo[s].mean(key) for s in seeds)
             for key in ("overshoot_m", "oscillation_count")}
    unstable = float(np.mean(np.concatenate([lyap[s].result.values("unstable") for s in seeds])))
    ppo_return = np.concatenate([ppo[s].result.values("episode_return") for s in seeds])
    lyap_return = np.concatenate([lyap[s].result.values("episode_return") for s in seeds])
    band = Summary.of(ppo_return)
    within = float(np.nanmean(lyap_return)) >= band.mean - band.ci95
    held = unstable == 0 and all(v == len(seeds) for v in lower.values()) and within
    where = "within PPO's 95 % interval or above" if within else "below PPO's 95 % interval"
    pooled_tests = []
    for key, what in (("overshoot_m", "overshoot"), ("oscillation_count", "oscillations")):
        a, b = (np.concatenate([rows[s].result.values(key) for s in seeds]) for rows in (lyap, ppo))
        pooled_tests.append(f"{what} {np.nanmean(a):.3g} vs {np.nanmean(b):.3g} "
                            f"(Welch p = {welch(a, b)[1]:.3g})")
    rings = [np.mean([row.rings for row in (rows[s] for s in seeds)]) for rows in (lyap, ppo)]
    return (f"Lyapunov PPO against PPO, seed by seed: unstable in {unstable:.1%} of its "
            f"episodes; lower mean overshoot on {lower['overshoot_m']} of {len(seeds)} seeds, "
            f"lower mean oscillation count on {lower['oscillation_count']} of {len(seeds)}; "
            f"return {fmt(lyap_return, '', 2)} against PPO's {fmt(ppo_return, '', 2)} "
            f"({where}): the goal {'holds' if held else 'does not hold'}. Pooled: "
            f"{'; '.join(pooled_tests)}; rings on {rings[0]:.0%} of episodes vs {rings[1]:.0%}")


def _complementary(rows: list[StabilityRow]) -> list[str]:
    """The paper's complementary-benefits claims in the family: ours (Lyapunov + advisor)
    against Lyapunov PPO alone (PPO + advisor alone is not trained here)."""
    pooled_rows = {row.label: row for row in rows if row.label.endswith("(pooled)")}
    ours, lyap = pooled_rows.get("`ours` (pooled)"), pooled_rows.get("`lyapunov` (pooled)")
    if ours is None or lyap is None:
        return []
    lines = []
    for key, what in (("final_error_m", "final error"), ("peak_force_n", "peak F_rep"),
                      ("overshoot_m", "overshoot")):
        verdict, test = compare(ours.result.values(key), lyap.result.values(key))
        lines.append(f"* ours below Lyapunov PPO alone on {what}: {verdict} ({test}; "
                     f"{fmt(ours.result.values(key), '', 3)} vs "
                     f"{fmt(lyap.result.values(key), '', 3)})")
    return lines


def _cell(value: float, digits: int = 3, percent: bool = False) -> str:
    if not math.isfinite(value):
        return "–"
    return f"{value:.0%}" if percent else f"{value:.{digits}f}"


def stability_section(r: Results) -> list[str]:
    """The section for every family with ``stability`` set (empty before any result)."""
    lines: list[str] = []
    for name, family in FAMILIES.items():
        if not family.stability:
            continue
        rows = stability_rows(r, name)
        if not rows:
            continue
        lines += [f"## Stability in the `{name}` family", "",
                  f"The `{name}` task family (envs/families.py; docs/training.md says why its "
                  "ranges): the target jumps within the episode and the obstacle enters toward "
                  "the path; an actuation delay of 0–12 physics steps (0–50 ms), an "
                  "uncompensated payload of 0–2 kg and 0.2 N m of joint friction that the policy "
                  "is not shown; damping allowed down to 0.5 N s/m. Held-out episodes "
                  f"({family.configuration}); per seed and pooled. *Rings*: ≥ {RING_COUNT} "
                  "reversals of the error rate in the episode (counted within each target's "
                  "segment, none across the jump); *unsettled*: not "
                  "within 5 cm of the last target at the end; settling time from the last "
                  "target change, over the episodes that settled; *energy along*: the share of "
                  "in-region rollout steps where the strict energy V + ε dU/dt fell with the "
                  "gain change charged (`avmc certify`); *eq. 7*: the learned critic's rate "
                  "there.", "",
                  "| controller | seed | return | unstable | rings | unsettled | overshoot (m) "
                  "| oscillations | settling (s) | final error (m) | peak F_rep (N) "
                  "| energy along | eq. 7 |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for row in rows:
            seed = "–" if row.seed is None else str(row.seed)
            lines.append(
                f"| {row.label} | {seed} | {_cell(row.mean('episode_return'), 2)} "
                f"| {_cell(row.mean('unstable'), percent=True)} "
                f"| {_cell(row.rings, percent=True)} | {_cell(row.unsettled, percent=True)} "
                f"| {_cell(row.mean('overshoot_m'))} | {_cell(row.mean('oscillation_count'), 1)} "
                f"| {_cell(row.mean('settling_time_s'), 2)} "
                f"| {_cell(row.mean('final_error_m'))} | {_cell(row.mean('peak_force_n'), 1)} "
                f"| {_cell(row.along_rate, percent=True)} "
                f"| {_cell(row.learned_rate, percent=True)} |")
        lines += ["", _lyapunov_verdict(rows) + ".", ""]
        complementary = _complementary(rows)
        if complementary:
            lines += ["The paper's complementary benefits in this family (ours = Lyapunov PPO "
                      "+ advisor; PPO + advisor alone is not trained here):", "",
                      *complementary, ""]
    return lines
