"""The paper's mechanism claims under fixed gains, for every reading of its text.

The paper explains its results by a mechanism: the end-effector alone (E) is the most accurate
and presses the obstacle hardest; spreading authority over links 4 and 6 (4-6-E, large alpha)
trades accuracy for safety and speed; beta matters little. Whether that mechanism is there at
all depends on the reading of eq. 1 (``envs/readings.py``), and it can be checked without any
training: with the same constant gains on every node, evaluate

* the three configurations: E, 6-E at alpha 0.5, 4-6-E at alpha 0.5, beta 0.5;
* 4-6-E over alpha in {0, 0.25, 0.5, 0.75, 1} x beta in {0, 0.5, 1};

for two gain sets: ``stiff`` (Kp 1500 N/m, Kd 80 N s/m: the rigid reach the paper's title is
about) and ``compliant`` (the hand-tuned Kp 300 N/m, Kd 40 N s/m). :func:`mechanism_claims`
judges each claim per reading with the report's rules (Welch tests, slopes against alpha).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict

from avmc.envs.config import EnvChoice, EnvConfig
from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.fixed_gains import constant_policy
from avmc.experiments.claims import MECHANISM, PAPER_CLAIMS
from avmc.experiments.jobs import Job
from avmc.experiments.spec import EnvJSON

__all__ = ["GAIN_SETS", "MECHANISM_CLAIMS", "SweepJob", "SweepResult", "fixed_gain_sweep",
           "mechanism_claims", "sweep_table"]

GAIN_SETS = {"stiff": (1500.0, 80.0), "compliant": (300.0, 40.0)}
ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)
BETAS = (0.0, 0.5, 1.0)
COMPARED = {"E": (), "6-E": (0.5,), "4-6-E": (0.5, 0.5)}  # coordination of each configuration
METRICS = ("final_error_m", "reach_time_s", "peak_force_n", "episode_return")
SWEEP_SEED = 0  # the held-out stream the study evaluates on
# (claim, what the paper claims, with its source): the mechanism entries of the claims table
MECHANISM_CLAIMS = tuple((PAPER_CLAIMS[k].short, PAPER_CLAIMS[k].cited) for k in MECHANISM)


class SweepResult(BaseModel):
    """Per-episode values: ``configurations[gain set][configuration][metric]`` and
    ``grid[gain set][metric]`` (alpha x beta x episode)."""

    model_config = ConfigDict(extra="allow")

    reading: str
    alphas: list[float]
    betas: list[float]
    configurations: dict[str, dict[str, dict[str, list[float | None]]]]
    grid: dict[str, dict[str, list[list[list[float | None]]]]]

    def values(self, gain_set: str, configuration: str, metric: str) -> np.ndarray:
        return _array(self.configurations[gain_set][configuration][metric])

    def cells(self, gain_set: str, metric: str) -> np.ndarray:
        """Mean over episodes per (alpha, beta) cell."""
        with np.errstate(all="ignore"):
            return np.nanmean(_array(self.grid[gain_set][metric]), axis=-1)


def _array(values) -> np.ndarray:
    return np.array(values, dtype=float)  # None -> nan


def _gains(configuration: str, stiffness: float, damping: float, coordination) -> np.ndarray:
    box = EnvConfig(configuration=configuration).gain_box()
    k = box.configuration.n_nodes
    values = np.array([stiffness] * k + [damping] * k + list(coordination))
    return box.to_action(box.split(values))


def fixed_gain_sweep(reading: str, episodes: int, env: EnvConfig | None = None) -> SweepResult:
    """Every configuration and (alpha, beta) cell of the module docstring under ``reading``,
    ``episodes`` held-out scenarios each; ``env``: the other settings (default: the defaults)."""
    configurations, grid = {}, {}

    def run(configuration: str, stiffness: float, damping: float, coordination) -> dict:
        action = _gains(configuration, stiffness, damping, coordination)
        cell_env = EnvChoice(reading=reading, configuration=configuration).apply(env)
        result = evaluate(constant_policy(action), cell_env, episodes, SWEEP_SEED)
        return {m: result.values(m) for m in METRICS}

    for name, (stiffness, damping) in GAIN_SETS.items():
        configurations[name] = {c: run(c, stiffness, damping, coordination)
                                for c, coordination in COMPARED.items()}
        cells = [[run("4-6-E", stiffness, damping, (a, b)) for b in BETAS] for a in ALPHAS]
        grid[name] = {m: [[cell[m] for cell in row] for row in cells] for m in METRICS}
    return SweepResult(reading=reading, alphas=list(ALPHAS), betas=list(BETAS),
                       configurations=configurations, grid=grid)


@dataclass(frozen=True)
class SweepJob(Job):
    """The fixed-gain sweep of one reading (cheap: evaluation only)."""

    kind = "sweep"
    Result = SweepResult

    reading: str
    episodes: int
    env: EnvJSON = field(default_factory=dict)  # the study's other env settings

    @property
    def id(self) -> str:
        return f"sweep/{self.reading}"

    def run(self, folder: Path, root: Path) -> SweepResult:
        return fixed_gain_sweep(self.reading, self.episodes, EnvConfig(**self.env))


def mechanism_claims(sweep: SweepResult, gain_set: str) -> list[tuple[str, str]]:
    """(verdict, the numbers) of each of MECHANISM_CLAIMS for one gain set of a sweep."""
    from avmc.experiments.verdicts import both, compare, minor, slope

    def v(configuration: str, metric: str) -> np.ndarray:
        return sweep.values(gain_set, configuration, metric)

    def mean(configuration: str, metric: str) -> float:
        x = v(configuration, metric)
        return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")

    alphas = sweep.alphas
    error = sweep.cells(gain_set, "final_error_m")
    force = sweep.cells(gain_set, "peak_force_n")
    reward = sweep.cells(gain_set, "episode_return")
    rows = []
    verdict, _ = both(compare(v("E", "final_error_m"), v("6-E", "final_error_m")),
                      compare(v("E", "final_error_m"), v("4-6-E", "final_error_m")))
    rows.append((verdict, f"E {mean('E', 'final_error_m'):.3f}, 6-E "
                          f"{mean('6-E', 'final_error_m'):.3f}, 4-6-E "
                          f"{mean('4-6-E', 'final_error_m'):.3f} m"))
    verdict, _ = both(compare(v("E", "peak_force_n"), v("6-E", "peak_force_n"), False),
                      compare(v("E", "peak_force_n"), v("4-6-E", "peak_force_n"), False))
    rows.append((verdict, f"E {mean('E', 'peak_force_n'):.1f}, 6-E "
                          f"{mean('6-E', 'peak_force_n'):.1f}, 4-6-E "
                          f"{mean('4-6-E', 'peak_force_n'):.1f} N"))
    verdict, _ = compare(v("4-6-E", "peak_force_n"), v("E", "peak_force_n"))
    rows.append((verdict, f"{mean('4-6-E', 'peak_force_n'):.1f} vs "
                          f"{mean('E', 'peak_force_n'):.1f} N"))
    verdict, _ = compare(v("4-6-E", "reach_time_s"), v("E", "reach_time_s"))
    rows.append((verdict, f"{mean('4-6-E', 'reach_time_s'):.3f} vs "
                          f"{mean('E', 'reach_time_s'):.3f} s"))
    for cells, positive, unit, digits in ((error, True, " m", 3), (reward, False, "", 1),
                                          (force, False, " N", 1)):
        verdict, _ = slope(alphas, cells, positive)
        with np.errstate(all="ignore"):
            ends = np.nanmean(cells[0]), np.nanmean(cells[-1])
        rows.append((verdict, f"α 0: {ends[0]:.{digits}f}, α 1: {ends[1]:.{digits}f}{unit}"))
    verdict, text = minor(error)
    rows.append((verdict, text + " m"))
    return rows


MARK = {"reproduced": "✓", "not reproduced": "✗", "inconclusive": "?"}


def sweep_table(sweeps: dict[str, SweepResult], chosen: str | None = None,
                trained: list[str] | None = None) -> list[str]:
    """Markdown: a row per mechanism claim, a column per reading (✓ reproduced, ✗ not, ?
    inconclusive; stiff gains first, compliant second), the trained study's verdicts in a last
    column when given; then the numbers behind the cells of ``chosen`` and ``literal``."""
    names = list(sweeps)
    header = " | ".join(f"{n}{' (this study)' if n == chosen else ''}" for n in names)
    extra = f" trained ({chosen}) |" if trained is not None else ""
    lines = ["Cells: stiff gains (Kp 1500 N/m, Kd 80 N s/m), then compliant (Kp 300, Kd 40); "
             "✓ reproduced, ✗ not reproduced, ? inconclusive (experiments/verdicts.py).", "",
             f"| claim | paper | {header} |{extra}",
             "|---|---|" + "---|" * (len(names) + (trained is not None))]
    cells = {n: {g: mechanism_claims(sweeps[n], g) for g in GAIN_SETS} for n in names}
    for i, (claim, paper) in enumerate(MECHANISM_CLAIMS):
        row = [" ".join(MARK[cells[n][g][i][0]] for g in GAIN_SETS) for n in names]
        last = f" {MARK.get(trained[i], trained[i])} |" if trained is not None else ""
        lines.append(f"| {claim} | {paper} | {' | '.join(row)} |{last}")
    counts = [" / ".join(str(sum(v == "reproduced" for v, _ in cells[n][g])) for g in GAIN_SETS)
              for n in names]
    last = f" {sum(v == 'reproduced' for v in trained)} |" if trained is not None else ""
    lines.append(f"| **reproduced (stiff / compliant)** | {len(MECHANISM_CLAIMS)} | "
                 f"{' | '.join(counts)} |{last}")
    shown = [n for n in dict.fromkeys((chosen or names[0], "literal")) if n in cells]
    lines += ["", "The numbers behind the cells (" + ", ".join(f"`{n}`" for n in shown)
              + "; every reading in the sweep files):", "",
              "| claim | " + " | ".join(f"{n}, {g}" for n in shown for g in GAIN_SETS) + " |",
              "|---|" + "---|" * (len(shown) * len(GAIN_SETS))]
    for i, (claim, _) in enumerate(MECHANISM_CLAIMS):
        lines.append(f"| {claim} | " + " | ".join(cells[n][g][i][1] for n in shown
                                                   for g in GAIN_SETS) + " |")
    return lines
