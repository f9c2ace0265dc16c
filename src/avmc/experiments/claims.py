"""The paper's claims, typed once: what each says, the paper's value, and how ours is judged.

:data:`PAPER_CLAIMS` is the one place the paper's numbers are written (a test checks that no
other source file spells them). The report's "Claims" table (:func:`claims`) judges every entry
on the trained study; the mechanism sweeps (experiments/sweeps.py) judge the
:data:`MECHANISM` entries under every reading with fixed gains.

How a claim is judged (experiments/verdicts.py): ``compare`` (Welch's t-test on per-episode
values pooled over seeds, two-sided, alpha 0.05), ``both`` (two comparisons), ``threshold`` (the
95 % CI above a level), ``slope`` (least-squares slope of the heatmap cells against alpha) and
``minor`` (the ranges of the marginal means).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avmc.evaluation.stats import Summary
from avmc.experiments.results import Results
from avmc.experiments.spec import HEATMAP_CONFIGURATION
from avmc.experiments.verdicts import both, compare, minor, slope, threshold

__all__ = ["E_PEAK_FORCE_N", "MECHANISM", "PAPER_BASELINE", "PAPER_CLAIMS", "PAPER_OURS",
           "Claim", "PaperClaim", "claims", "fmt", "trained_mechanism"]

E_PEAK_FORCE_N = 80.0  # Figs. 5-6: E alone presses the obstacle with more than this
# Fig. 4 (4-6-E): the hand-tuned VMC baseline of the paper's ref. [9] and the paper's Stage 3
PAPER_BASELINE = {"final_error_m": 0.0858, "reach_time_s": 0.429}
PAPER_OURS = {"final_error_m": 0.0762, "reach_time_s": 0.150}


@dataclass(frozen=True)
class PaperClaim:
    """One claim of the paper: the report's wording, the paper's value (as the report prints
    it), where the paper makes it, how it is judged, and its wording in the mechanism table."""

    claim: str
    paper: str
    source: str
    judged: str
    short: str = ""  # the mechanism table's row (MECHANISM entries only)

    @property
    def cited(self) -> str:
        """The paper's value with its source: "Fig. 6: 22.6 N vs > 80 N"."""
        return self.paper if self.paper == self.source else f"{self.source}: {self.paper}"


PAPER_CLAIMS: dict[str, PaperClaim] = {
    "error_vs_baseline": PaperClaim(
        "Ours (Stage 3) has a lower final error than the VMC baseline (4-6-E)",
        f"{PAPER_OURS['final_error_m']:.4f} vs {PAPER_BASELINE['final_error_m']:.4f} m",
        "Fig. 4", "compare"),
    "faster_than_baseline": PaperClaim(
        "Ours reaches the target faster than the baseline",
        f"{PAPER_OURS['reach_time_s']:.3f} vs {PAPER_BASELINE['reach_time_s']:.3f} s", "Fig. 4",
        "compare"),
    "error_vs_rl": PaperClaim(
        "Ours has a lower final error than conventional RL (4-6-E)", "lower (Fig. 5)",
        "Fig. 5", "compare"),
    "force_vs_rl": PaperClaim(
        "Ours presses the obstacle less than conventional RL (4-6-E, peak F_rep: the priority "
        "of the study's safety-first task)", "implied (Sec. 3.1)", "Sec. 3.1", "compare"),
    "refinement_error": PaperClaim(
        "Refinement improves the policy from Stage 1 to Stage 3", "Fig. 3", "Fig. 3",
        "compare"),
    "refinement_force": PaperClaim(
        "Refinement lowers peak F_rep from Stage 1 to Stage 3 (the task's priority)", "Fig. 3",
        "Fig. 3", "compare"),
    "e_lowest_error": PaperClaim(
        "E has the lowest final error of the three configurations", "lowest", "Fig. 6",
        "both", short="E has the lowest final error"),
    "e_presses_hardest": PaperClaim(
        f"E presses the obstacle with more than {E_PEAK_FORCE_N:g} N",
        f"> {E_PEAK_FORCE_N:g} N", "Figs. 5-6", "threshold",
        short="E presses the obstacle hardest"),
    "nodes_faster": PaperClaim(
        "4-6-E reaches faster than E", "0.108 vs 0.200 s", "Fig. 6", "compare",
        short="4-6-E reaches faster than E"),
    "nodes_press_less": PaperClaim(
        "4-6-E presses the obstacle less than E", f"22.6 N vs > {E_PEAK_FORCE_N:g} N", "Fig. 6",
        "compare", short="4-6-E presses less than E"),
    "complementary_error": PaperClaim(
        "Complementary benefits: Lyapunov + advisor beats either alone (4-6-E final error)",
        "implied", "Sec. 3", "both"),
    "complementary_force": PaperClaim(
        "Complementary benefits on the task's priority: Lyapunov + advisor presses less than "
        "either alone (4-6-E peak F_rep)", "implied", "Sec. 3", "both"),
    "alpha_accuracy": PaperClaim(
        "Small α favours accuracy (final error grows with α)", "Fig. 7", "Fig. 7", "slope",
        short="Small α favours accuracy (error grows with α)"),
    "alpha_reward": PaperClaim(
        "Small α favours reward (return falls with α)", "Fig. 7", "Fig. 7", "slope",
        short="Small α favours reward (return falls with α)"),
    "alpha_safety": PaperClaim(
        "Large α favours safety (F_rep falls with α)", "Fig. 7", "Fig. 7", "slope",
        short="Large α favours safety (F_rep falls with α)"),
    "beta_minor": PaperClaim(
        "β matters less than α (final error)", "β minor", "Fig. 7", "minor",
        short="β matters less than α (final error)"),
}
# the claims about the mechanism (nodes and coordination), judged under every reading
MECHANISM = ("e_lowest_error", "e_presses_hardest", "nodes_press_less", "nodes_faster",
             "alpha_accuracy", "alpha_reward", "alpha_safety", "beta_minor")
# heatmap claims: (claim, heatmap metric, the slope the paper claims is positive)
SLOPES = (("alpha_accuracy", "final_error_m", True), ("alpha_reward", "return", False),
          ("alpha_safety", "peak_force_n", False))


@dataclass(frozen=True)
class Claim:
    """A judged claim: the report's row and claims.json's entry."""

    claim: str
    paper: str
    ours: str
    test: str
    verdict: str

    @classmethod
    def of(cls, key: str, ours: str, judged: tuple[str, str]) -> Claim:
        verdict, test = judged
        entry = PAPER_CLAIMS[key]
        return cls(entry.claim, entry.paper, ours, test, verdict)


def fmt(x: np.ndarray, unit: str = "", digits: int = 3) -> str:
    return Summary.of(x).text(unit, digits)


def claims(r: Results, heat) -> list[Claim]:
    """Every claim of :data:`PAPER_CLAIMS` judged on the study (the heatmap's when there is
    one)."""
    c4 = HEATMAP_CONFIGURATION
    ours_err, base_err, ppo_err = (r.final(m, c4) for m in ("ours", "hand-tuned", "ppo"))
    ours_t, base_t = (r.final(m, c4, "reach_time_s") for m in ("ours", "hand-tuned"))
    ours_f, ppo_f = (r.final(m, c4, "peak_force_n") for m in ("ours", "ppo"))
    success = {m: np.nanmean(r.final(m, c4, "success")) for m in ("ours", "ppo")}
    s1, s1_f = r.episodes("ours", c4, 1), r.episodes("ours", c4, 1, "peak_force_n")
    e_err, e6_err = r.final("ours", "E"), r.final("ours", "6-E")
    e_force, e_t = r.final("ours", "E", "peak_force_n"), r.final("ours", "E", "reach_time_s")
    lyap_err, adv_err = (r.final(m, c4) for m in ("lyapunov", "advisor"))
    lyap_f, adv_f = (r.final(m, c4, "peak_force_n") for m in ("lyapunov", "advisor"))
    rows = [
        Claim.of("error_vs_baseline", f"{fmt(ours_err, ' m')} vs {fmt(base_err, ' m')}",
                 compare(ours_err, base_err)),
        Claim.of("faster_than_baseline", f"{fmt(ours_t, ' s')} vs {fmt(base_t, ' s')}",
                 compare(ours_t, base_t)),
        Claim.of("error_vs_rl", f"{fmt(ours_err, ' m')} vs {fmt(ppo_err, ' m')}",
                 compare(ours_err, ppo_err)),
        Claim.of("force_vs_rl", f"{fmt(ours_f, ' N', 1)} vs {fmt(ppo_f, ' N', 1)}; success "
                 f"{success['ours']:.2f} vs {success['ppo']:.2f}", compare(ours_f, ppo_f)),
        Claim.of("refinement_error", f"{fmt(ours_err, ' m')} vs {fmt(s1, ' m')}",
                 compare(ours_err, s1)),
        Claim.of("refinement_force", f"{fmt(ours_f, ' N', 1)} vs {fmt(s1_f, ' N', 1)}",
                 compare(ours_f, s1_f)),
        Claim.of("e_lowest_error", f"E {fmt(e_err, ' m')}, 6-E {fmt(e6_err, ' m')}, "
                 f"4-6-E {fmt(ours_err, ' m')}",
                 both(compare(e_err, e6_err), compare(e_err, ours_err))),
        Claim.of("e_presses_hardest", fmt(e_force, " N", 1),
                 threshold(e_force, E_PEAK_FORCE_N)),
        Claim.of("nodes_faster", f"{fmt(ours_t, ' s')} vs {fmt(e_t, ' s')}",
                 compare(ours_t, e_t)),
        Claim.of("nodes_press_less", f"{fmt(ours_f, ' N', 1)} vs {fmt(e_force, ' N', 1)}",
                 compare(ours_f, e_force)),
        Claim.of("complementary_error", f"both {fmt(ours_err, ' m')}, Lyapunov only "
                 f"{fmt(lyap_err, ' m')}, advisor only {fmt(adv_err, ' m')}",
                 both(compare(ours_err, lyap_err), compare(ours_err, adv_err))),
        Claim.of("complementary_force", f"both {fmt(ours_f, ' N', 1)}, Lyapunov only "
                 f"{fmt(lyap_f, ' N', 1)}, advisor only {fmt(adv_f, ' N', 1)}",
                 both(compare(ours_f, lyap_f), compare(ours_f, adv_f))),
    ]
    if heat is not None:
        for key, metric, positive in SLOPES:
            values = heat.cells(metric)
            rows.append(Claim.of(key, f"α = 0: {np.nanmean(values[0]):.3g}, α = 1: "
                                 f"{np.nanmean(values[-1]):.3g} (mean over β)",
                                 slope(heat.grid, values, positive)))
        verdict, text = minor(heat.cells("final_error_m"))
        rows.append(Claim.of("beta_minor", text + " m",
                             (verdict, "descriptive: ranges of the marginal means")))
    return rows


def trained_mechanism(r: Results, heat) -> list[str]:
    """The trained study's verdict on each of :data:`MECHANISM` (its own reading)."""
    c4, e = HEATMAP_CONFIGURATION, "E"
    err = {c: r.final("ours", c) for c in ("E", "6-E", c4)}
    force = {c: r.final("ours", c, "peak_force_n") for c in ("E", "6-E", c4)}
    verdicts = [
        both(compare(err[e], err["6-E"]), compare(err[e], err[c4]))[0],
        both(compare(force[e], force["6-E"], False), compare(force[e], force[c4], False))[0],
        compare(force[c4], force[e])[0],
        compare(r.final("ours", c4, "reach_time_s"), r.final("ours", e, "reach_time_s"))[0],
    ]
    if heat is None:
        return verdicts + ["–"] * 4
    for _, metric, positive in SLOPES:
        verdicts.append(slope(heat.grid, heat.cells(metric), positive)[0])
    verdicts.append(minor(heat.cells("final_error_m"))[0])
    return verdicts
