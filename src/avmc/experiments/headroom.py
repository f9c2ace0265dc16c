"""The numbers of the report's "Adaptation headroom": each gain law and learned policy of a task
family against the family's tuned constant gains, and the verdict.

A law is compared episode by episode with the constant gains (paired: the same held-out
scenarios), a learned policy by Welch (pooled over seeds) and at the seed level (a t-test of the
seed means against the constant's mean). The share of the headroom a learned policy claims is
given only where the best law's gain is significant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avmc.evaluation.stats import paired, welch
from avmc.experiments.results import Results, pooled
from avmc.experiments.spec import FAMILIES, FAMILY_METHODS

__all__ = ["FamilyHeadroom", "HeadroomRow", "family_headroom"]


@dataclass(frozen=True)
class HeadroomRow:
    label: str
    returns: np.ndarray
    final_error_m: np.ndarray
    peak_force_n: np.ndarray
    versus: str  # against the constant gains: the difference and its test


@dataclass(frozen=True)
class FamilyHeadroom:
    rows: list[HeadroomRow]
    verdict: str


def _versus(label: str, ret: np.ndarray, base: np.ndarray) -> tuple[str, float]:
    is_law = label.startswith("law") and len(ret) == len(base)
    test, p_value = ("paired", paired(ret, base)[1]) if is_law else (
        "Welch", welch(ret, base)[1])
    if label == "law `constant`":
        return "–", p_value
    if is_law and np.array_equal(ret, base):  # its tuning kept the constant gains
        return "+0.00: the constant gains (tuning found nothing better)", p_value
    return f"{np.nanmean(ret) - np.nanmean(base):+.2f}, {test} p = {p_value:.3g}", p_value


def _verdict(best_law: str, best_mean: float, best_p: float, base: np.ndarray,
             learned: dict, seed_means: dict) -> str:
    gap = best_mean - float(np.nanmean(base))
    if gap <= 0:
        return "no law beats the constant gains: nothing to adapt on these scenarios"
    if not best_p < 0.05:
        return (f"best: {best_law}, {gap:+.2f} over the constant gains, not significant "
                f"(p = {best_p:.3g}): no headroom measured at this scale")
    verdict = f"best: {best_law}, {gap:+.2f} over the constant gains (p = {best_p:.3g})"
    for label, result in learned.items():
        ret = result.values("episode_return")
        closed = (float(np.nanmean(ret)) - best_mean + gap) / gap
        verdict += (f"; {label.removeprefix('learned ')} claims {closed:.0%} of it "
                    f"(its own gain: Welch p = {welch(ret, base)[1]:.3g}")
        means = np.asarray(seed_means.get(label, []))
        if means.size > 1:  # the seed as the unit: t over seed means vs the constant's
            above = int(np.sum(means > np.nanmean(base)))
            p_seed = paired(means, np.full(means.size, np.nanmean(base)))[1]
            verdict += (f"; seed level: {above} of {means.size} seeds above the "
                        f"constant's mean, t-test over seed means p = {p_seed:.3g}")
        verdict += ")"
    return verdict


def family_headroom(r: Results, name: str) -> FamilyHeadroom | None:
    """The headroom rows and verdict of task family ``name``; None before its constant gains
    are tuned."""
    study, family = r.study, FAMILIES[name]
    constant = r.result(study.schedule(name, "constant"))
    if constant is None:
        return None
    base = constant.values("episode_return")
    results = [(f"law `{law}`", r.result(study.schedule(name, law))) for law in family.laws]
    seed_means = {}  # learned label -> each seed's mean held-out return
    for method in FAMILY_METHODS:
        parts = [x for x in map(r.result, study.family_evaluations(name, method))
                 if x is not None]
        if parts:
            results.append((f"learned `{method}`", pooled(parts)))
            seed_means[f"learned `{method}`"] = [
                float(np.nanmean(x.values("episode_return"))) for x in parts]
    rows, best = [], ("constant", float(np.nanmean(base)), math.nan)
    for label, result in results:
        if result is None:
            continue
        ret = result.values("episode_return")
        versus, p_value = _versus(label, ret, base)
        rows.append(HeadroomRow(label, ret, result.values("final_error_m"),
                                result.values("peak_force_n"), versus))
        if label.startswith("law") and np.nanmean(ret) > best[1]:
            best = (label, float(np.nanmean(ret)), p_value)
    learned = {lbl: res for lbl, res in results if lbl.startswith("learned") and res}
    return FamilyHeadroom(rows, _verdict(*best, base, learned, seed_means))
