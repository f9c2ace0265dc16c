"""What one PPO update costs by each route, measured in one run (docs/training.md, "The
learner").

One update is SB3's: 2048 transitions, 10 epochs x 8 minibatches of 256, 2 x 128 Tanh policy and
value MLPs, Adam with global-norm clipping. The same rollout buffer is updated by

* ``sb3``: ``PPO.train()`` as SB3 ships it;
* ``torch loop``: a hand-written loop over the policy's ``evaluate_actions`` (no SB3
  bookkeeping), fused Adam;
* ``torch.compile``: that loop with the loss compiled by ``torch.compile`` (inductor; its
  compilation time is printed apart);
* ``jax (ours)``: ``avmc.rl.fused.ppo_update``, every epoch and minibatch in one XLA program.

Prints ``ROUTE: N ms per update`` (median of ``--repeats``) and, for the compiled routes, the
first call's time. One torch / XLA thread. Usage:

    python benchmarks/learner_probe.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from avmc.rl.config import build_config
from avmc.rl.fused import FusedLearner
from avmc.rl.policy import set_torch_threads
from avmc.rl.train import build_model, make_vec_env


class _Nothing(BaseCallback):
    def _on_step(self) -> bool:
        return True


def torch_update(model, loss_fn) -> None:
    """10 epochs x 8 minibatches over the buffer with ``loss_fn`` and the policy's Adam."""
    policy = model.policy
    for _ in range(model.n_epochs):
        for batch in model.rollout_buffer.get(model.batch_size):
            loss = loss_fn(batch.observations, batch.actions, batch.old_log_prob,
                           batch.advantages, batch.returns)
            policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), model.max_grad_norm)
            policy.optimizer.step()


def ppo_loss(policy, clip: float, vf_coef: float):
    def loss_fn(obs, actions, old_log_prob, advantages, returns):
        values, log_prob, _ = policy.evaluate_actions(obs, actions)
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_prob - old_log_prob)
        surrogate = th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip, 1 + clip))
        return -surrogate.mean() + vf_coef * th.mean((returns - values.flatten()) ** 2)

    return loss_fn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    set_torch_threads(1)
    with TemporaryDirectory() as tmp:
        config = build_config({})
        model = build_model(config, make_vec_env(config, 0), Path(tmp))
        model.tensorboard_log = None
        model.set_logger(Logger(None, []))  # SB3's default makes a folder in the temp dir
        model._setup_learn(config.rollout_steps, None)
        callback = _Nothing()
        callback.init_callback(model)
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        buffer = copy.deepcopy(model.rollout_buffer)
        loss = ppo_loss(model.policy, 0.2, config.vf_coef)
        compiled = th.compile(loss)
        routes = {
            "sb3": lambda: PPO.train(model),
            "torch loop": lambda: torch_update(model, loss),
            "torch.compile": lambda: torch_update(model, compiled),
            "jax (ours)": lambda: FusedLearner.train(model),
        }
        for name, update in routes.items():
            times = []
            for _ in range(args.repeats + 1):
                model.rollout_buffer = copy.deepcopy(buffer)
                start = time.perf_counter()
                update()
                times.append(time.perf_counter() - start)
            first = f" (first call {times[0]:.1f} s)" if name in ("torch.compile",
                                                                  "jax (ours)") else ""
            print(f"{name}: {1e3 * float(np.median(times[1:])):.0f} ms per update{first}",
                  flush=True)


if __name__ == "__main__":
    main()
