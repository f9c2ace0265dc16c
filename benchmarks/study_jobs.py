"""What a study's training job costs, by parts, run two at a time as ``avmc reproduce`` runs them.

The study keeps both cores busy with two jobs; a Lyapunov PPO job then cannot hide its critic
fit (dispatched to XLA's own thread, beside the rollout) on a free core, as it does when it
trains alone. For ``ppo`` and ``lyapunov-ppo`` (4-6-E, the default config, ``avmc train
--steps N``) this runs the algorithm alone, then two copies at once (other seeds), and prints
each run's wall time and its time by parts (summed over the run, and the first call apart
from the others' mean; one rollout and one update per 2048 steps, the envs' steps 256 per
rollout, the falsifier every second update):
the rollout (of which the vectorised envs' steps behind LeanVecNormalize), PPO's compiled
update (its first call loads or compiles the XLA program, which a study's worker does once
for all its jobs), and for lyapunov-ppo the
constraint's post-processing (which first waits for the critic fit in flight), the
falsifier and the final held-out evaluation; then the lyapunov-ppo job's cost in ppo jobs,
alone and two at a time. Usage:

    python benchmarks/study_jobs.py [--steps 92160]
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import sys
import tempfile
import time

PARTS = (  # (module, class or None, attribute, label)
    ("avmc.rl.fused", "FusedLearner", "collect_rollouts", "rollout"),
    ("avmc.rl.normalization", "LeanVecNormalize", "step_wait", "  envs' steps"),
    ("avmc.rl.fused", None, "ppo_update", "PPO update"),
    ("avmc.rl.lyapunov", "LyapunovPPO", "_apply_constraint", "constraint (waits for critic)"),
    ("avmc.rl.lyapunov", "LyapunovPPO", "falsify", "falsifier"),
    ("avmc.rl.train", "HeldOutEvaluation", "evaluate", "final evaluation"),
)


def _timed(function, label, totals):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            elapsed = time.perf_counter() - start
            totals.setdefault(f"{label}, first call", elapsed)
            totals[label] = totals.get(label, 0.0) + elapsed
            totals[f"{label}, calls"] = totals.get(f"{label}, calls", 0) + 1
    return wrapper


def _train(algo: str, seed: int, steps: int, results) -> None:
    import importlib

    totals: dict[str, float] = {}
    for module_name, class_name, attribute, label in PARTS:
        module = importlib.import_module(module_name)
        owner = getattr(module, class_name) if class_name else module
        setattr(owner, attribute, _timed(getattr(owner, attribute), label, totals))
    from avmc.cli import main

    with tempfile.TemporaryDirectory() as out:
        sys.argv = ["avmc", "train", "--algo", algo, "--steps", str(steps), "--seeds",
                    str(seed), "--out", out]
        start = time.perf_counter()
        with contextlib.suppress(SystemExit):  # argparse's exit, as from the shell
            main()
        results.put((algo, seed, time.perf_counter() - start, dict(totals)))


def _run(jobs: list[tuple[str, int]], steps: int) -> list[tuple]:
    context = mp.get_context("spawn")
    results = context.Queue()
    processes = [context.Process(target=_train, args=(algo, seed, steps, results))
                 for algo, seed in jobs]
    for p in processes:
        p.start()
    out = [results.get() for _ in processes]
    for p in processes:
        p.join()
    return sorted(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=92_160)
    args = parser.parse_args()
    walls: dict[tuple[str, str], float] = {}
    for algo in ("ppo", "lyapunov-ppo"):
        for mode, jobs in (("alone", [(algo, 0)]), ("two at a time", [(algo, 1), (algo, 2)])):
            runs = _run(jobs, args.steps)
            walls[algo, mode] = sum(r[2] for r in runs) / len(runs)
            for _, seed, wall, totals in runs:
                print(f"{algo} seed {seed}, {mode}: {wall:.1f} s (with the process's start)")
                for _, _, _, label in PARTS:
                    if label in totals:
                        first, calls = totals[f"{label}, first call"], totals[f"{label}, calls"]
                        line = f"    {label:30s} {totals[label]:6.2f} s in {calls:5d} calls"
                        if calls > 1:
                            rest = (totals[label] - first) / (calls - 1)
                            line += f" (the first {first:.2f} s, the others {rest * 1e3:.2f} ms)"
                        print(line)
    for mode in ("alone", "two at a time"):
        ratio = walls["lyapunov-ppo", mode] / walls["ppo", mode]
        print(f"lyapunov-ppo job / ppo job, {mode}: {ratio:.2f}")


if __name__ == "__main__":
    main()
