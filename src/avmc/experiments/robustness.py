"""Robustness: metrics against the size of disturbances the controller does not know.

Each disturbance of :class:`avmc.envs.reach.Disturbances` is swept alone over ``LEVELS`` (level
0 is the undisturbed env), for every controller, with and without the passivity filter, on the
same held-out scenarios. Sensor noise is one knob: position noise sigma [m] with velocity noise
10 sigma [m/s]; the actuation delay is held at each level [physics steps]. A knob is set on top
of the controller's own env's disturbances (the ``dynamic`` family's delay, payload and
friction stay where the knob is another), and level 0 is that env as it is.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from avmc.envs.config import EnvConfig
from avmc.evaluation.evaluate import evaluate, merge_evaluations
from avmc.evaluation.records import write_csv_rows
from avmc.experiments.controllers import ResolvedController

__all__ = ["LEVELS", "markdown_table", "robustness", "write_rows"]

LEVELS = {
    "push_impulse_n_s": (0.0, 1.0, 2.0, 4.0),
    "payload_kg": (0.0, 0.5, 1.0, 2.0),
    "joint_friction_nm": (0.0, 0.5, 1.0, 2.0),
    "sensor_noise_m": (0.0, 0.002, 0.005, 0.01),
    "actuation_delay_steps": (0.0, 4.0, 8.0, 12.0),
}
UNITS = {"push_impulse_n_s": "push impulse (N s)", "payload_kg": "payload (kg)",
         "joint_friction_nm": "joint friction (N m)", "sensor_noise_m": "position noise σ (m)",
         "actuation_delay_steps": "actuation delay (physics steps)"}
ROW_FIELDS = ("controller", "safety_filter", "disturbance", "level", "episodes",
              "final_error_m", "final_error_ci95", "success_rate", "reach_time_s", "peak_force_n",
              "unstable_rate", "filter_active_fraction")


def disturbance_config(name: str, level: float) -> dict:
    if name == "sensor_noise_m":
        return {"position_noise_m": level, "velocity_noise_m_s": 10.0 * level}
    if name == "actuation_delay_steps":
        return {name: (int(level), int(level))}
    return {name: level}


def robustness(controllers: list[ResolvedController], episodes: int, seed: int,
               filters: tuple[str, ...] = ("none", "tank"),
               levels: dict[str, tuple[float, ...]] = LEVELS, log=print) -> list[dict]:
    """One row per controller x filter x disturbance x level (level 0 evaluated once)."""
    rows = []
    for controller in controllers:
        done: dict[str, dict] = {}
        record = controller.env.model_dump(mode="json")
        base = {k: v for k, v in record.items() if k not in ("safety_filter", "disturbances")}
        own = record["disturbances"]
        for safety_filter in filters:
            for name, values in levels.items():
                for level in values:
                    disturbances = {**own, **(disturbance_config(name, level)
                                              if level > 0 else {})}
                    env_config = {**base, "safety_filter": safety_filter,
                                  "disturbances": disturbances}
                    key = json.dumps(env_config, sort_keys=True)
                    if key not in done:
                        done[key] = merge_evaluations([
                            evaluate(f, EnvConfig(**env_config), episodes, seed,
                                     policy_needs_env=True)
                            for f in controller.factories])
                    result = done[key]
                    s = result.summary
                    active = s.filter_active_fraction
                    rows.append({
                        "controller": controller.label, "safety_filter": safety_filter,
                        "disturbance": name, "level": level, "episodes": len(result.episodes),
                        "final_error_m": s.final_error_m.mean,
                        "final_error_ci95": s.final_error_m.ci95,
                        "success_rate": s.success_rate.mean,
                        "reach_time_s": s.reach_time_s.mean,
                        "peak_force_n": s.peak_force_n.mean,
                        "unstable_rate": s.unstable_rate.mean,
                        "filter_active_fraction": active.mean if active else math.nan,
                    })
            log(f"{controller.label}, filter {safety_filter}: done")
    return rows


def write_rows(rows: list[dict], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "robustness.csv"
    write_csv_rows(path, ROW_FIELDS, rows)
    return path


def markdown_table(rows: list[dict]) -> str:
    """Final error (m) and success per controller/filter (rows) and disturbance level (columns)."""
    lines = []
    for name, values in LEVELS.items():
        chosen = [r for r in rows if r["disturbance"] == name]
        if not chosen:
            continue
        lines.append(f"**{UNITS[name]}** — final error in m (success rate)\n")
        lines.append("| controller | filter | " + " | ".join(f"{v:g}" for v in values) + " |")
        lines.append("|---|---|" + "---|" * len(values))
        keys = sorted({(r["controller"], r["safety_filter"]) for r in chosen},
                      key=lambda k: ([r["controller"] for r in rows].index(k[0]), k[1]))
        for controller, safety_filter in keys:
            cells = []
            for v in values:
                match = [r for r in chosen if r["controller"] == controller
                         and r["safety_filter"] == safety_filter and r["level"] == v]
                cells.append(f"{match[0]['final_error_m']:.3f} ({match[0]['success_rate']:.2f})"
                             if match else "–")
            lines.append(f"| {controller} | {safety_filter} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
