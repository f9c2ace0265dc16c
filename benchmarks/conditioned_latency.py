"""A task text to the conditioned policy's first action from a cold start, and its cost a step.

Prints, in one run: the seconds from a fresh Python process to the first action of a conditioned
policy held at a text the offline advisor reads (imports, the reader's encoder, the policy and
its observation statistics, an env's first observation, the first call), each part timed in
that process (its exit, the modules' teardown, is not counted), and the same in a process that
finds no bytecode (as where PYTHONDONTWRITEBYTECODE is set and nothing was compiled at install);
then the policy's microseconds per step held at that text against the same run's policy fed its
observation with the features already appended (what conditioning adds per step). Usage:

    python benchmarks/conditioned_latency.py RUN/seed-0 [--task "..."] [--steps 2000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from tempfile import TemporaryDirectory

COLD = r"""
import time, sys
start_epoch = time.time()
t0 = time.perf_counter()
import numpy as np
from avmc.llm.advisors import OfflineAdvisor
from avmc.rl.run import TrainedRun
t1 = time.perf_counter()
run = TrainedRun.open(sys.argv[1])
advisor = OfflineAdvisor({"stiffness_n_per_m": (0, 1e9), "damping_n_s_per_m": (0, 1e9)})
guidance = advisor.advise(sys.argv[2], None, 1).parsed()
t2 = time.perf_counter()
policy = run.policy(guidance=guidance)
t3 = time.perf_counter()
from avmc.envs.reach import ReachEnv
obs = ReachEnv(config=run.env).reset(seed=0)[0]
t4 = time.perf_counter()
policy(obs)
t5 = time.perf_counter()
first_action_epoch = time.time()
print(f"{t1 - t0:.3f} {t2 - t1:.3f} {t3 - t2:.3f} {t4 - t3:.3f} {t5 - t4:.3f} "
      f"{start_epoch:.6f} {first_action_epoch:.6f}")
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a conditioned run folder (RUN/seed-N)")
    parser.add_argument("--task", default="Never press the glass with more than 5 N.")
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    with TemporaryDirectory() as empty:
        for name, extra in (("cold start to first action", {}),
                            # Python looks for bytecode in an empty folder and writes none: what
                            # a process pays where PYTHONDONTWRITEBYTECODE is set and nothing
                            # was compiled at install (`make install` compiles it)
                            ("the same, compiling every module from source",
                             {"PYTHONPYCACHEPREFIX": empty, "PYTHONDONTWRITEBYTECODE": "1"})):
            launched = time.time()  # the process's exit (its modules' teardown) is not counted
            out = subprocess.run([sys.executable, "-c", COLD, args.run, args.task], check=True,
                                 capture_output=True, text=True,
                                 env={**os.environ, **extra}).stdout.split()
            imports, read, load, env, first, started, acted = map(float, out)
            print(f"{name}: {acted - launched:.2f} s (process start and interpreter "
                  f"{started - launched:.2f}, imports {imports:.2f}, reading the text "
                  f"{read:.2f}, loading the policy {load:.2f}, an env {env:.2f}, first action "
                  f"{first * 1e3:.1f} ms)")

    import numpy as np

    from avmc.envs.reach import ReachEnv
    from avmc.llm.conditioning import guidance_features, neutral_guidance
    from avmc.rl.run import TrainedRun, policy_from_model

    run = TrainedRun.open(args.run)
    model, vec_normalize = run.load_model()
    held = run.policy(model, vec_normalize, guidance=neutral_guidance())
    bare = policy_from_model(model, vec_normalize)
    obs = ReachEnv(config=run.env).reset(seed=0)[0]
    appended = np.concatenate([obs, guidance_features(neutral_guidance())])
    timings = {}
    for name, policy, x in (("held at a Guidance", held, obs), ("features given", bare,
                                                                 appended)):
        policy(x)
        start = time.perf_counter()
        for _ in range(args.steps):
            policy(x)
        timings[name] = (time.perf_counter() - start) / args.steps * 1e6
    print(f"per step: {timings['held at a Guidance']:.0f} us held at a Guidance, "
          f"{timings['features given']:.0f} us with the features given: ratio "
          f"{timings['held at a Guidance'] / timings['features given']:.2f}")


if __name__ == "__main__":
    main()
