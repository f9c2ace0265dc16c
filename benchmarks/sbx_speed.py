"""SBX's PPO (Stable-Baselines-Jax) beside SB3's loops and the fused learner, in one run.

SBX is not a dependency of avmc: install it beside the package (``pip install sbx-rl``; it
needs flax and tfp-nightly) to run this. The three learners train the same PPO (4-6-E, the
default config: 8 envs, rollout 2048, minibatch 256, 10 epochs, lr 3e-4, 2 x 128 tanh policy
and value MLPs, observation and reward normalisation), each warmed up by one update, then
taking turns as in ``train_speed.py``. SBX and SB3's loops run behind SB3's VecNormalize, the
fused learner behind its own LeanVecNormalize (the default of each). Prints ``NAME: N steps/s``
end to end and ``NAME: M ms per update`` (the mean time of ``train()``, the whole update).
Usage:

    python benchmarks/sbx_speed.py [--steps 40960] [--rounds 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

from train_speed import learner_runner

from avmc.rl.config import build_config
from avmc.rl.policy import set_torch_threads
from avmc.rl.train import build_model, make_vec_env


def sbx_model(config):
    import flax.linen as nn
    from sbx import PPO as SbxPPO

    return SbxPPO(
        "MlpPolicy", make_vec_env(config, 0), learning_rate=config.learning_rate,
        n_steps=config.rollout_steps // config.n_envs, batch_size=config.batch_size,
        n_epochs=config.n_epochs, gamma=config.gamma, gae_lambda=config.gae_lambda,
        clip_range=config.clip_range, ent_coef=config.ent_coef, vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm, seed=0, verbose=0,
        policy_kwargs={"net_arch": {"pi": list(config.hidden_units),
                                    "vf": list(config.hidden_units)},
                       "activation_fn": nn.tanh})


def timed_train(model) -> list[float]:
    """Record the seconds of every ``model.train()`` call in the list returned."""
    seconds: list[float] = []
    train = model.train

    def timed() -> None:
        start = time.perf_counter()
        train()
        seconds.append(time.perf_counter() - start)

    model.train = timed
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    try:
        import sbx  # noqa: F401
    except ImportError:
        raise SystemExit("SBX is not installed: pip install sbx-rl") from None
    set_torch_threads(1)
    with TemporaryDirectory() as tmp:
        models = {}
        for learner in ("sb3", "fused"):
            config = build_config({"algo": "ppo", "learner": learner})
            models[f"ppo [{learner}]"] = build_model(config, make_vec_env(config, 0), Path(tmp))
        models["ppo [sbx]"] = sbx_model(build_config({"algo": "ppo", "learner": "sb3"}))
        updates = {key: timed_train(model) for key, model in models.items()}
        runners = {key: learner_runner(model) for key, model in models.items()}
        for times in updates.values():
            times.clear()  # the warm-up's compilation is not counted
        steps, seconds = dict.fromkeys(runners, 0), dict.fromkeys(runners, 0.0)
        chunk = max(args.steps // args.rounds, 2048)
        for _ in range(args.rounds):
            for key, run in runners.items():
                start = time.perf_counter()
                steps[key] += run(chunk)
                seconds[key] += time.perf_counter() - start
    sb3 = steps["ppo [sb3]"] / seconds["ppo [sb3]"]
    for key in runners:
        rate = steps[key] / seconds[key]
        per_update = 1e3 * sum(updates[key]) / max(len(updates[key]), 1)
        print(f"{key}: {rate:.0f} steps/s ({rate / sb3:.2f}x SB3's loops), "
              f"{per_update:.0f} ms per update")


if __name__ == "__main__":
    main()
