"""The sweep behind the ``dynamic`` family's ranges (docs/training.md, "The dynamic family"):
constant gains in the family with the actuation delay held at each value, before any learning.

For the paper family's best constant gains (shipped best-fixed, mapped by their SI values), the
hand-tuned gains and a grid of end-effector gains on E, it prints per delay the share of
episodes that went unstable (the simulation's own criterion), that ring (>= RING_COUNT
reversals of the error rate, experiments/stability_family.py) or that did not settle within
5 cm of the last target, with the mean overshoot, oscillation count and final error. Every
row plays the same held-out scenarios (eval stream, seed 0), the delay overridden.

    python benchmarks/dynamic_family_sweep.py [--episodes 20] [--delays 0,4,8,12,16]
"""

from __future__ import annotations

import argparse

import numpy as np

from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.evaluation.episode import run_episode
from avmc.evaluation.evaluate import trace_metrics
from avmc.evaluation.fixed_gains import fixed_gain_factory
from avmc.experiments.stability_family import RING_COUNT
from avmc.robot.scenario import sample_scenarios


def with_delay(config: EnvConfig, steps: int) -> EnvConfig:
    d = config.disturbances.model_copy(update={"actuation_delay_steps": (steps, steps)})
    return config.model_copy(update={"disturbances": d})


def row(label: str, env: ReachEnv, policy, scenarios) -> str:
    m = [trace_metrics(run_episode(env, policy, s), env.step_s) for s in scenarios]
    share = lambda flags: f"{np.mean(flags):4.2f}"  # noqa: E731
    mean = lambda key: np.nanmean([getattr(e, key) for e in m])  # noqa: E731
    return (f"{label:34s} unstable {share([e.unstable for e in m])}  rings "
            f"{share([e.oscillation_count >= RING_COUNT for e in m])}  unsettled "
            f"{share([not np.isfinite(e.settling_time_s) for e in m])}  overshoot "
            f"{mean('overshoot_m'):.3f} m  osc {mean('oscillation_count'):5.1f}  final "
            f"{mean('final_error_m'):.3f} m  return {mean('episode_return'):8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--delays", default="0,4,8,12,16")
    args = parser.parse_args()
    for delay in (int(d) for d in args.delays.split(",")):
        print(f"-- actuation delay {delay} steps ({delay / 240 * 1000:.0f} ms)")
        for nodes in ("4-6-E", "E"):
            env = ReachEnv(config=with_delay(EnvChoice(family="dynamic",
                                                       configuration=nodes).apply(), delay))
            scenarios = sample_scenarios(args.episodes, 0, "eval", env.distribution)
            paper = EnvChoice(configuration=nodes).apply()
            for name in ("best-fixed", "hand-tuned"):
                policy = fixed_gain_factory(name, paper)[0](env)
                print(row(f"{nodes} {name} (paper's)", env, policy, scenarios), flush=True)
        box = env.gain_box
        for kp in (300.0, 1500.0):
            for kd in (0.5, 5.0, 30.0, 120.0):
                action = box.to_action(box.split(np.array([kp, kd]))).astype(np.float32)
                print(row(f"E Kp {kp:6.0f} Kd {kd:5.1f}", env, lambda _, a=action: a,
                          scenarios), flush=True)


if __name__ == "__main__":
    main()
