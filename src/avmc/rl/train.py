"""Training runs: vectorised envs, PPO / Lyapunov PPO, run folders, checkpoints and resume.

A run folder holds::

    config.json        the resolved TrainConfig
    manifest.json      command, versions, git commit, seed, timings (updated at checkpoints)
    status.json        {"state": "running" | "interrupted" | "finished", "num_timesteps",
                       "checkpoint", ...}
    curve.csv          one row per finished training episode
    updates.csv        one row per PPO update: the gains, alpha and beta the policy chose, its
                       std, the advantage scale, explained variance, KL (``ActionLog``)
    evaluations.csv    one row per evaluation on held-out scenarios
    checkpoints/       model_<steps>.zip, vecnormalize_<steps>.pkl, state_<steps>.pkl
    model.zip, vecnormalize.pkl   the final policy
    tb/                TensorBoard logs
    .lock              held while a process trains in the folder

A checkpoint is taken at a rollout boundary and holds everything the run needs to go on as if
it had not stopped: the model and its optimiser, the normalisation statistics, the state of
every environment (the episodes in flight, their random streams), the random states of torch
and numpy, and the learning curve's per-episode accumulators. :func:`train_run` with
``resume=True`` continues from the newest one: rows written after it are dropped, and the
episodes in flight go on, so the curve equals an uninterrupted run's. A finished run can be
extended to more steps the same way; any other change of settings is refused
(:func:`plan_run`), and a second process that tries to train in a folder in use is refused.
"""

from __future__ import annotations

import contextlib
import math
import pickle
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from pydantic import ValidationError
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from avmc.envs.reach import ReachEnv
from avmc.errors import InputError, validation_message
from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.manifest import manifest
from avmc.evaluation.metrics import SUCCESS_RADIUS_M
from avmc.evaluation.records import (
    CURVE_FIELDS,
    CsvLog,
    differences,
    folder_lock,
    read_csv_rows,
    read_record,
    write_atomically,
    write_csv_rows,
    write_json,
)
from avmc.llm.conditioning import (
    ConditionedReward,
    GuidanceDistribution,
    guidance_features,
    neutral_guidance,
)
from avmc.llm.shaping import ShapedReward, clip_to_priors, prior_action_bounds
from avmc.rl.config import TrainConfig, initial_action
from avmc.rl.fused import FusedPPO
from avmc.rl.lyapunov import LyapunovPPO, descent_violation, outside_ball, task_cost
from avmc.rl.normalization import LeanVecNormalize
from avmc.rl.policy import algorithm_class, policy_from_model, set_torch_threads
from avmc.rl.run import MODEL_FILE, conditioned_policy
from avmc.rl.unpickling import load_model, read_vec_normalize

__all__ = ["build_model", "load_run_config", "make_vec_env", "mark_interrupted", "plan_run",
           "read_status", "train_run", "write_policy_arrays"]

EVAL_FIELDS = ("timesteps", "return", "final_error_m", "success_rate", "peak_force_n",
               "decrease_rate")


# ----------------------------------------------------------------------------- building blocks
class FreshInfoVecEnv(DummyVecEnv):
    """DummyVecEnv without its per-step ``deepcopy`` of the infos, and with a plain copy of
    a Box observation buffer instead of a ``deepcopy`` of its dict.

    ReachEnv (and Monitor, ShapedReward above it) build a new info dict of new values on every
    step, so the copy protects nothing here; it cost about 6 % of a PPO training step.
    """

    def _obs_from_buf(self):
        if set(self.buf_obs) == {None}:  # a Box space: dict_to_obs returns the one array
            return self.buf_obs[None].copy()
        return super()._obs_from_buf()

    def step_wait(self):
        for i in range(self.num_envs):
            obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = \
                self.envs[i].step(self.actions[i])
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                self.buf_infos[i]["terminal_observation"] = obs
                obs, self.reset_infos[i] = self.envs[i].reset()
            self._save_obs(i, obs)
        return (self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones),
                list(self.buf_infos))


def make_vec_env(config: TrainConfig, seed: int) -> VecEnv:
    """``n_envs`` Monitor-wrapped ReachEnvs in one process (cheaper than subprocesses here)."""
    settings = config.env
    if config.algo == "lyapunov-ppo" and config.lyapunov.candidate == "energy":
        # what the energy constraint reads
        settings = settings.model_copy(update={"report_stored_energy": True})

    def factory(rank: int):
        def init():
            env: gym.Env = Monitor(ReachEnv(config=settings))  # Monitor: the raw eq. 9 return
            if config.observe_guidance:  # eq. 12, the policy reading the Guidance it serves
                env = ConditionedReward(env, GuidanceDistribution(), fixed=config.guidance)
            elif config.guidance is not None:  # eq. 12: PPO maximises the return of R^LLM
                env = ShapedReward(env, config.guidance)
            elif config.conditioning is not None:  # eq. 12 under a Guidance per episode
                env = ConditionedReward(env, config.conditioning.distribution)
            env.reset(seed=seed + rank)
            env.action_space.seed(seed + rank)
            return env
        return init

    venv: VecEnv = FreshInfoVecEnv([factory(i) for i in range(config.n_envs)])
    if config.normalize_observations or config.normalize_rewards:
        venv = normalizer(config)(venv, norm_obs=config.normalize_observations,
                                  norm_reward=config.normalize_rewards, gamma=config.gamma)
    return venv


def normalizer(config: TrainConfig) -> type[VecNormalize]:
    """The fused learner's LeanVecNormalize (rl/normalization.py: SB3's numbers, bit for bit,
    at a sixth of the cost); SB3's own VecNormalize with ``learner: sb3``."""
    return LeanVecNormalize if config.learner == "fused" else VecNormalize


def load_normalizer(config: TrainConfig, path: Path, venv: VecEnv) -> VecNormalize:
    """The statistics file ``path`` around ``venv``, as :func:`normalizer` would hold them,
    read without running code from it."""
    normalize = read_vec_normalize(path)
    normalize.set_venv(venv)
    return LeanVecNormalize.of(normalize) if config.learner == "fused" else normalize


def build_model(config: TrainConfig, venv: VecEnv, run_dir: Path) -> PPO:
    rate = config.learning_rate
    kwargs = dict(
        policy="MlpPolicy",
        env=venv,
        # SB3 calls a schedule with the progress remaining, 1 -> 0 over the run
        learning_rate=rate if config.learning_rate_schedule == "constant"
        else LinearSchedule(rate),
        n_steps=config.rollout_steps // config.n_envs,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,  # eq. 8: the gamma-discounted return
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        policy_kwargs=dict(net_arch=dict(pi=list(config.hidden_units),
                                         vf=list(config.hidden_units)),
                           activation_fn=th.nn.Tanh, log_std_init=config.log_std_init),
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    if config.algo == "lyapunov-ppo":
        model = LyapunovPPO(**kwargs, n_nodes=config.env.n_nodes, lyapunov=config.lyapunov,
                            env_config=config.env.model_dump(mode="json"),
                            guidance_distribution=None if config.conditioning is None else
                            config.conditioning.distribution.model_dump(mode="json"))
    else:
        model = FusedPPO(**kwargs)
    model.fused = config.learner == "fused"
    start = initial_action(config)
    if start is not None:  # SB3 starts the action net's weights at gain 0.01: the bias decides
        with th.no_grad():
            model.policy.action_net.bias[:] = th.as_tensor(start, dtype=th.float32)
    return model


@dataclass(frozen=True)
class LinearSchedule:
    """A learning rate that falls linearly from ``start`` to 0 over the run (picklable)."""

    start: float

    def __call__(self, progress_remaining: float) -> float:
        return self.start * progress_remaining


# ----------------------------------------------------------------------------- callbacks
class LearningCurve(BaseCallback):
    """Writes one curve.csv row per finished training episode (raw, unnormalised return)."""

    def __init__(self, path: Path, first_episode: int, timestep_s: float,
                 state: dict | None = None) -> None:
        super().__init__()
        self.log = CsvLog(path, CURVE_FIELDS)
        self.episode = first_episode
        self.timestep_s = timestep_s
        self._restored = state

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self.peak = np.zeros(n)
        self.reach = np.full(n, math.nan)
        self.steps = np.zeros(n, dtype=int)
        if self._restored is not None:  # the episodes in flight at the checkpoint go on
            self.peak[:], self.reach[:] = self._restored["peak"], self._restored["reach"]
            self.steps[:] = self._restored["steps"]
            self._restored = None

    def state(self) -> dict | None:
        """The accumulators of the episodes in flight (None before training has started)."""
        if not hasattr(self, "peak"):
            return None
        return {"peak": self.peak.copy(), "reach": self.reach.copy(),
                "steps": self.steps.copy(), "episode": self.episode}

    def _on_step(self) -> bool:
        stats = getattr(self.model, "last_lyapunov_stats", {})
        for i, info in enumerate(self.locals["infos"]):
            self.steps[i] += 1
            self.peak[i] = max(self.peak[i], info.get("force_rep_n", 0.0))
            if math.isnan(self.reach[i]) and info.get("error_m", math.inf) < SUCCESS_RADIUS_M:
                self.reach[i] = self.steps[i] * self.timestep_s
            if "episode" in info:  # Monitor: the episode just ended
                self.log.append({
                    "episode": self.episode,
                    "timesteps": self.num_timesteps,
                    "return": info["episode"]["r"],
                    "final_error_m": info.get("error_m", math.nan),
                    "reach_time_s": self.reach[i],
                    "peak_force_n": self.peak[i],
                    "lyapunov_multiplier": stats.get("multiplier", math.nan),
                    "decrease_rate_batch": stats.get("decrease_rate_batch", math.nan),
                })
                self.episode += 1
                self.peak[i], self.reach[i], self.steps[i] = 0.0, math.nan, 0
        return True


class ActionLog(BaseCallback):
    """One updates.csv row per PPO update: what the policy did in the rollout (the mean and
    spread of every gain in SI units, alpha and beta, clipped into the box as the controller saw
    them), the policy's std, the scale of the reward advantage, and what SB3 logged about the
    update (explained variance, KL, clip fraction, losses). The same numbers go to TensorBoard
    under ``actions/``."""

    TRAIN_KEYS = ("explained_variance", "approx_kl", "clip_fraction", "entropy_loss",
                  "policy_gradient_loss", "value_loss", "std")

    def __init__(self, path: Path, config: TrainConfig) -> None:
        super().__init__()
        self.box = config.env.gain_box()
        names = self.box.action_names()
        self.fields = ("timesteps", *[f"{n}_{stat}" for n in names for stat in ("mean", "std")],
                       "policy_std", "advantage_std", *[f"train_{k}" for k in self.TRAIN_KEYS])
        self.log = CsvLog(path, self.fields)
        self.pending: dict | None = None

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        values = self.box.fill_many(buffer.actions.reshape(-1, buffer.actions.shape[-1]))
        row = {"timesteps": self.num_timesteps}
        for j, name in enumerate(self.box.action_names()):
            row[f"{name}_mean"], row[f"{name}_std"] = values[:, j].mean(), values[:, j].std()
            self.logger.record(f"actions/{name}_mean", row[f"{name}_mean"])
        row["policy_std"] = _policy_std(self.model)
        row["advantage_std"] = float(buffer.advantages.std())
        self.logger.record("actions/policy_std", row["policy_std"])
        self.pending = row

    def _write(self) -> None:
        if self.pending is None:
            return
        logged = self.model.logger.name_to_value
        for key in self.TRAIN_KEYS:
            self.pending[f"train_{key}"] = logged.get(f"train/{key}", math.nan)
        self.log.append(self.pending)
        self.pending = None

    def _on_rollout_start(self) -> None:
        self._write()  # the last update's figures are in the logger now

    def _on_training_end(self) -> None:
        self._write()

    def _on_step(self) -> bool:
        return True


def _policy_std(model: PPO) -> float:
    """Mean action std of the policy (the state-independent part for gSDE)."""
    with th.no_grad():
        if model.use_sde:
            return float(model.policy.action_dist.get_std(model.policy.log_std).mean())
        return float(th.exp(model.policy.log_std).mean())


class Checkpointer(BaseCallback):
    """Saves a checkpoint at rollout boundaries every ``every`` steps (module docstring)."""

    def __init__(self, run: _Run, every: int, last_saved: int) -> None:
        super().__init__()
        self.run, self.every, self.last_saved = run, every, last_saved

    def _on_rollout_start(self) -> None:
        if self.num_timesteps - self.last_saved >= self.every:
            self.run.checkpoint(self.model)
            self.last_saved = self.num_timesteps

    def _on_step(self) -> bool:
        return True


class HeldOutEvaluation(BaseCallback):
    """Deterministic episodes on held-out scenarios every ``every`` steps (evaluations.csv)."""

    def __init__(self, run_dir: Path, config: TrainConfig, last_eval: int) -> None:
        super().__init__()
        self.log = CsvLog(run_dir / "evaluations.csv", EVAL_FIELDS)
        self.config, self.last_eval = config, last_eval

    def _on_rollout_start(self) -> None:
        if self.num_timesteps - self.last_eval >= self.config.eval_every:
            self.evaluate()
            self.last_eval = self.num_timesteps

    def _on_training_end(self) -> None:
        if self.num_timesteps > self.last_eval:
            self.evaluate()

    def evaluate(self) -> dict:
        row = evaluate_with_lyapunov(self.model, self.config, self.config.eval_episodes,
                                     seed=self.config.seed)
        row["timesteps"] = self.num_timesteps
        self.log.append(row)
        for key in ("return", "final_error_m", "decrease_rate"):
            self.logger.record(f"eval/{key}", row[key])
        return row

    def _on_step(self) -> bool:
        return True


class Progress(BaseCallback):
    """A bar with steps/s and ETA on a terminal; plain lines every 10 % otherwise."""

    def __init__(self, total: int, label: str) -> None:
        super().__init__()
        self.total, self.label = total, label
        self.interactive = sys.stderr.isatty()
        self.bar = None

    def _on_training_start(self) -> None:
        self.start_steps, self.start_time = self.num_timesteps, time.perf_counter()
        self.next_report = self.num_timesteps + self.total // 10
        if self.interactive:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step",
                            desc=self.label, dynamic_ncols=True)

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.num_timesteps - self.bar.n)
        elif self.num_timesteps >= self.next_report:
            rate = (self.num_timesteps - self.start_steps) / (time.perf_counter() - self.start_time)
            eta = (self.total - self.num_timesteps) / max(rate, 1e-9)
            print(f"[{self.label}] {self.num_timesteps}/{self.total} steps, {rate:.0f} steps/s, "
                  f"ETA {eta:.0f} s", flush=True)
            self.next_report += self.total // 10
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ----------------------------------------------------------------------------- evaluation
def evaluate_with_lyapunov(model: PPO, config: TrainConfig, episodes: int, seed: int) -> dict:
    """Deterministic held-out episodes: metrics and, for Lyapunov PPO, the fraction of
    transitions that satisfy the descent condition under the current critic."""
    policy = policy_from_model(model, model.get_vec_normalize_env())
    features = None
    if config.guidance is not None:
        if config.observe_guidance:
            features = guidance_features(config.guidance)
            policy = conditioned_policy(policy, features)
        policy = clip_to_priors(policy, *prior_action_bounds(config.guidance,
                                                             config.env.gain_box()))
    elif config.conditioning is not None:  # held out at equal priorities
        features = guidance_features(neutral_guidance())
        policy = conditioned_policy(policy, features)
    result = evaluate(policy, config.env.model_dump(), episodes, seed)
    satisfied = []
    if isinstance(model, LyapunovPPO):
        for trace in result.traces:
            raw_obs = trace.observations.astype(float)
            if features is not None:
                raw_obs = np.hstack([raw_obs, np.tile(features, (len(raw_obs), 1))])
            values = model.lyapunov_values(model.policy_observations(raw_obs))
            cost = task_cost(raw_obs[:-1], model.n_nodes, model.lyapunov)
            delta = descent_violation(values[:-1], values[1:], cost, model.lyapunov.descent_rate)
            asked = outside_ball(raw_obs[:-1], model.n_nodes, model.lyapunov)  # the stated ball
            satisfied.extend((delta[asked] <= 0.0).tolist())
    summary = result.summary
    return {
        "return": summary.episode_return.mean,
        "final_error_m": summary.final_error_m.mean,
        "success_rate": summary.success_rate.mean,
        "peak_force_n": summary.peak_force_n.mean,
        "decrease_rate": float(np.mean(satisfied)) if satisfied else math.nan,
    }


# ----------------------------------------------------------------------------- run folders
def _read_status(run_dir: Path) -> dict | None:
    path = run_dir / "status.json"
    return read_status(path) if path.exists() else None


def read_status(path: Path) -> dict:
    """A run's status.json: its state and the steps it has trained (InputError naming the
    file if it is no such record, or counts steps below 0)."""
    status = read_record(path, "run status", required={"state": str, "num_timesteps": int},
                         typed={"checkpoint": int})
    for name in ("num_timesteps", "checkpoint"):
        if isinstance(status.get(name), int) and status[name] < 0:
            raise InputError(f"run status {path}: {name!r} is {status[name]}, below 0: a "
                             f"damaged record")
    return status


def load_run_config(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise InputError(f"{run_dir} is not a training run (no config.json)")
    try:
        return TrainConfig(**read_record(path, "run config"))
    except ValidationError as err:
        raise InputError(validation_message(err, f"run config {path}")) from None


def resume_configs(root: Path, overrides: dict, source: str | None
                   ) -> tuple[list[Path], list[TrainConfig]]:
    """(run folders, configs) to resume under ``root`` (one run or its seed-N runs): each
    run's stored config changed by ``overrides`` (a partial TrainConfig; its ``env`` merged
    into the stored env); :func:`plan_run` says whether the change is allowed."""
    from avmc.rl.config import build_config
    from avmc.rl.run import CONFIG_FILE, seed_folders

    root = Path(root)
    folders = [root] if (root / CONFIG_FILE).exists() else seed_folders(root, CONFIG_FILE)
    if not folders:
        raise InputError(f"{root} holds no training run to resume")
    configs = []
    for folder in folders:
        stored = load_run_config(folder).model_dump(mode="json")
        merged = {**stored, **{k: v for k, v in overrides.items() if k != "env"}}
        merged["env"] = {**stored["env"], **overrides.get("env", {})}
        configs.append(build_config(merged, source))
    return folders, configs


def plan_run(run_dir: Path, config: TrainConfig, resume: bool = False,
             requested_steps: int | None = None) -> str:
    """What :func:`train_run` will do in ``run_dir``: "start", "resume", "extend" (a finished
    run trained on to more steps) or "finished" (nothing left); InputError if the folder is in
    use, holds a run with other settings, an unfinished run without ``resume``, or a finished
    run of more steps than ``requested_steps`` (what the user asked for, before the budget was
    rounded up to whole rollouts)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"run folder {run_dir} exists and is not a folder")
    with folder_lock(run_dir, "run folder", create=False):
        pass  # only checks that no other process trains there now
    status = _read_status(run_dir)
    if status is None:
        return "start"
    stored = load_run_config(run_dir)
    old = stored.model_dump(mode="json")
    new = config.model_dump(mode="json")
    changed = differences({**old, "total_steps": 0}, {**new, "total_steps": 0})
    if changed:
        raise InputError(f"{run_dir} holds a run made with other settings "
                         f"({'; '.join(changed[:4])}); train into another --out")
    done = int(status["num_timesteps"])
    if status["state"] == "finished":
        if requested_steps is not None and requested_steps < done:
            raise InputError(f"{run_dir} is already trained for {done} steps, more than the "
                             f"{requested_steps} asked for: --steps may only extend a finished "
                             f"run; train into another --out")
        if config.total_steps > done:
            if status.get("checkpoint") != done:  # an extension starts from the finished model
                raise InputError(f"run status {run_dir / 'status.json'} says finished at {done} "
                                 f"steps but names no checkpoint of them (checkpoint "
                                 f"{status.get('checkpoint')!r}): it cannot be extended; "
                                 f"train into another --out")
            _check_logs(run_dir)
            return "extend"
        if config.total_steps != stored.total_steps and config.total_steps < done:
            raise InputError(f"{run_dir} is already trained for {done} steps, more than the "
                             f"{config.total_steps} asked for; train into another --out")
        return "finished"
    if not resume:
        raise InputError(f"{run_dir} holds an unfinished run; continue it with --resume")
    _check_logs(run_dir)
    return "resume"


def _check_logs(run_dir: Path) -> None:
    """InputError naming the first of a run's logs and records a resume would continue that
    is not avmc's (another header, not a record), before any work starts."""
    for name, fields in (("curve.csv", CURVE_FIELDS), ("evaluations.csv", EVAL_FIELDS),
                         ("updates.csv", ("timesteps",))):
        read_csv_rows(run_dir / name, fields)
    _read_manifest(run_dir)


def _env_stack(venv: VecEnv) -> tuple[VecNormalize | None, DummyVecEnv]:
    if isinstance(venv, VecNormalize):
        return venv, venv.venv
    return None, venv


def _monitor(env: gym.Env) -> Monitor:
    while not isinstance(env, Monitor):
        env = env.env
    return env


def _conditioned(env: gym.Env) -> ConditionedReward | None:
    return env if isinstance(env, ConditionedReward) else None


class _Run:
    """One training process in a run folder: checkpoints, their restore, timings."""

    def __init__(self, run_dir: Path, config: TrainConfig, venv: VecEnv,
                 wall_before_s: float) -> None:
        self.run_dir, self.config, self.venv = run_dir, config, venv
        self.wall_before_s = wall_before_s
        self.start = time.perf_counter()
        self.curve: LearningCurve | None = None

    @property
    def wall_s(self) -> float:
        return self.wall_before_s + time.perf_counter() - self.start

    def checkpoint(self, model: PPO, state: str = "running") -> int:
        folder = self.run_dir / "checkpoints"
        folder.mkdir(exist_ok=True)
        steps = int(model.num_timesteps)
        # every file temp-then-rename: a write that fails leaves the last good one whole
        write_atomically(folder / f"model_{steps}.zip", model.save)
        normalize, dummy = _env_stack(self.venv)
        if normalize is not None:
            write_atomically(folder / f"vecnormalize_{steps}.pkl",
                             lambda tmp: normalize.save(str(tmp)))
        snapshot = {
            "envs": [{"reach": env.unwrapped.snapshot(),
                      "monitor_rewards": list(_monitor(env).rewards),
                      "conditioning": None if (c := _conditioned(env)) is None else c.state()}
                     for env in dummy.envs],
            "returns": None if normalize is None else normalize.returns.copy(),
            "rng": {"torch": th.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002 - SB3 seeds it
                    "python": random.getstate()},
            "curve": self.curve.state() if self.curve is not None else None,
        }
        write_atomically(folder / f"state_{steps}.pkl",
                         lambda tmp: tmp.write_bytes(pickle.dumps(snapshot)))
        write_json(self.run_dir / "status.json", {
            "state": state, "num_timesteps": steps, "checkpoint": steps,
            "wall_time_s": self.wall_s})
        return steps

    def restore(self, checkpoint: int) -> tuple[PPO, dict | None]:
        """The model at ``checkpoint`` with every env and random state as it was then."""
        folder = self.run_dir / "checkpoints"
        normalize, dummy = _env_stack(self.venv)
        if normalize is not None and (folder / f"vecnormalize_{checkpoint}.pkl").exists():
            self.venv = load_normalizer(self.config, folder / f"vecnormalize_{checkpoint}.pkl",
                                        dummy)
            normalize = self.venv
        # force_reset=False: the observation the model last saw belongs to the envs restored
        # below (SB3 would otherwise reset them at the first learn() step)
        model = load_model(algorithm_class(self.config.algo), folder / f"model_{checkpoint}.zip",
                           env=self.venv, device="cpu", force_reset=False)
        model.fused = self.config.learner == "fused"
        state_path = folder / f"state_{checkpoint}.pkl"
        if not state_path.exists():  # a checkpoint of an older avmc: fresh episodes
            model.set_random_seed(self.config.seed + 7919 * checkpoint)
            model._last_obs = None  # SB3 resets the envs at the first step
            return model, None
        with state_path.open("rb") as f:
            snapshot = pickle.load(f)
        for env, saved in zip(dummy.envs, snapshot["envs"], strict=True):
            env.unwrapped.restore(saved["reach"])
            if (conditioned := _conditioned(env)) is not None:
                conditioned.restore(saved["conditioning"])
            _monitor(env).rewards = list(saved["monitor_rewards"])
            _monitor(env).needs_reset = False
        if normalize is not None and snapshot["returns"] is not None:
            normalize.returns = snapshot["returns"]
        th.set_rng_state(snapshot["rng"]["torch"])
        np.random.set_state(snapshot["rng"]["numpy"])  # noqa: NPY002 - SB3 seeds it
        random.setstate(snapshot["rng"]["python"])
        return model, snapshot["curve"]


def train_run(
    run_dir: Path, config: TrainConfig, resume: bool = False, warm_start: Path | None = None,
    prepare: Callable[[PPO, VecEnv, Path], None] | None = None, label: str | None = None,
) -> dict:
    """Train (start, resume or extend) one run in ``run_dir``; returns its final status.
    ``label``: what its progress lines are headed by (default: algorithm, nodes and seed).

    ``warm_start``: a finished run folder whose policy, critics and normalisation statistics
    this run starts from (its own step count starts at 0). ``prepare(model, venv, run_dir)``:
    called once on a fresh run's model before it learns (the conditioned policy's start,
    ``experiments/conditioned.py``); a resumed run goes on from its checkpoint instead.
    """
    run_dir = Path(run_dir)
    action = plan_run(run_dir, config, resume)
    if action == "finished":
        return _read_status(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with folder_lock(run_dir, "run folder"):
        return _train_locked(run_dir, config, action, warm_start, prepare,
                             label or f"{config.algo} {config.env.configuration} "
                                      f"seed {config.seed}")


def _restore_latest_usable(run: _Run, checkpoint: int) -> tuple[int, PPO, dict | None]:
    """(steps, model, curve state) of the latest checkpoint up to ``checkpoint`` that loads: a
    damaged or missing one (a disk that filled up, a file deleted) is said and skipped."""
    import zipfile

    folder = run.run_dir / "checkpoints"
    saved = sorted((int(p.stem.split("_")[-1]) for p in folder.glob("model_*.zip")
                    if p.stem.split("_")[-1].isdigit()), reverse=True)
    for steps in [s for s in saved if s <= checkpoint]:
        try:
            model, curve_state = run.restore(steps)
        except (zipfile.BadZipFile, EOFError, pickle.UnpicklingError, OSError, ValueError,
                KeyError, RuntimeError) as err:
            print(f"{run.run_dir}: checkpoint at {steps} steps cannot be loaded "
                  f"({type(err).__name__}: {str(err)[:120]}); trying the one before",
                  file=sys.stderr)
            continue
        if steps != checkpoint:
            print(f"{run.run_dir}: resuming from the checkpoint at {steps} steps (the one at "
                  f"{checkpoint} is missing or damaged)", file=sys.stderr)
        return steps, model, curve_state
    raise InputError(f"{run.run_dir} holds no checkpoint that loads (the last was at "
                     f"{checkpoint} steps); train into another --out")


def _train_locked(run_dir: Path, config: TrainConfig, action: str,
                  warm_start: Path | None, prepare=None, label: str = "") -> dict:
    set_torch_threads(config.torch_threads)
    status = _read_status(run_dir) or {}
    write_json(run_dir / "config.json", config.model_dump(mode="json"))
    checkpoint = status.get("checkpoint") if action in ("resume", "extend") else None
    start_steps = checkpoint or 0
    run = _Run(run_dir, config, make_vec_env(config, config.seed),
               status.get("wall_time_s", 0.0) if checkpoint is not None else 0.0)
    curve_state = None
    if checkpoint is not None:
        checkpoint, model, curve_state = _restore_latest_usable(run, checkpoint)
        start_steps = checkpoint
        # the curve continues from the checkpoint: drop rows written after it
        rows = _rows_up_to(run_dir / "curve.csv", CURVE_FIELDS, checkpoint)
        write_csv_rows(run_dir / "curve.csv", CURVE_FIELDS, rows)
        evals = _rows_up_to(run_dir / "evaluations.csv", EVAL_FIELDS, checkpoint)
        write_csv_rows(run_dir / "evaluations.csv", EVAL_FIELDS, evals)
        first_episode = len(rows)
        last_eval = int(evals[-1]["timesteps"]) if evals else 0
    else:
        for stale in ("curve.csv", "evaluations.csv", "status.json"):
            (run_dir / stale).unlink(missing_ok=True)
        if warm_start is not None:
            model = _warm_start(Path(warm_start), run, run_dir)
        else:
            model = build_model(config, run.venv, run_dir)
        if prepare is not None:
            prepare(model, run.venv, run_dir)
        first_episode, last_eval = 0, 0
    previous = _read_manifest(run_dir) if checkpoint is not None else {}
    segments = [*previous.get("segments", []), {"from_steps": start_steps, "action": action}]
    warm = str(warm_start) if warm_start is not None else previous.get("warm_start")
    timestep = run.venv.unwrapped.envs[0].unwrapped.step_s
    run.curve = LearningCurve(run_dir / "curve.csv", first_episode, timestep, curve_state)
    if checkpoint is not None:  # like the curve, the update log continues from the checkpoint
        updates = _rows_up_to(run_dir / "updates.csv", ("timesteps",), checkpoint)
        if updates:
            write_csv_rows(run_dir / "updates.csv", list(updates[0]), updates)
    else:
        (run_dir / "updates.csv").unlink(missing_ok=True)
    callbacks = CallbackList([
        run.curve,
        ActionLog(run_dir / "updates.csv", config),
        Checkpointer(run, config.checkpoint_every, start_steps),
        HeldOutEvaluation(run_dir, config, last_eval),
        Progress(config.total_steps, label),
    ])
    write_json(run_dir / "manifest.json", manifest(
        config.seed, run.wall_before_s, resumed_from=checkpoint, state="running",
        warm_start=warm, segments=segments))
    if config.total_steps > 0:  # 0: a conditioned run's distilled start, saved as it is
        try:
            model.learn(total_timesteps=max(config.total_steps - start_steps, 1),
                        callback=callbacks, reset_num_timesteps=checkpoint is None,
                        tb_log_name=config.algo)
        except KeyboardInterrupt:  # Ctrl-C: say so where a reader looks (resume as before)
            mark_interrupted(run_dir)
            raise
    write_atomically(run_dir / MODEL_FILE, model.save)
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        write_atomically(run_dir / "vecnormalize.pkl", lambda tmp: vec_normalize.save(str(tmp)))
    if config.conditioning is not None or config.observe_guidance:  # no torch to serve it
        write_policy_arrays(run_dir, model, vec_normalize)
    steps = run.checkpoint(model, state="finished")  # a finished run can be extended later
    segments[-1].update(to_steps=steps, wall_s=time.perf_counter() - run.start)
    write_json(run_dir / "manifest.json", manifest(
        config.seed, run.wall_s, resumed_from=checkpoint, state="finished", num_timesteps=steps,
        warm_start=warm, segments=segments,
        steps_per_s=(steps - start_steps) / max(time.perf_counter() - run.start, 1e-9)))
    run.venv.close()
    return _read_status(run_dir)


def mark_interrupted(run_dir: Path) -> None:
    """status.json and manifest.json of a run stopped while "running" say "interrupted" (its
    last checkpoint and step count kept: ``--resume`` goes on from there)."""
    for name in ("status.json", "manifest.json"):
        path = Path(run_dir) / name
        if path.exists():
            record = read_record(path, "run record")
            if record.get("state") == "running":
                write_json(path, {**record, "state": "interrupted"})


def write_policy_arrays(folder: Path, model: PPO, vec_normalize) -> None:
    """``folder/policy.npz`` of ``model``'s policy (rl/inference.py), if NumPy can serve it."""
    from avmc.rl.fused import deterministic_numpy_policy, torch_parameters
    from avmc.rl.inference import ARRAYS_FILE, save_policy_arrays

    if deterministic_numpy_policy(model.policy) is None:
        return
    space = model.policy.action_space
    write_atomically(Path(folder) / ARRAYS_FILE, lambda tmp: save_policy_arrays(
        tmp, torch_parameters(model.policy), space.low, space.high, vec_normalize))


def _warm_start(source: Path, run: _Run, run_dir: Path) -> PPO:
    """A model continuing from the finished run in ``source`` (its normalisation too), with
    this run's Lyapunov settings."""
    if not (source / MODEL_FILE).exists():
        raise InputError(f"cannot warm-start from {source}: it holds no finished {MODEL_FILE}")
    normalize, dummy = _env_stack(run.venv)
    if (source / "vecnormalize.pkl").exists() and normalize is not None:
        run.venv = load_normalizer(run.config, source / "vecnormalize.pkl", dummy)
    model = load_model(algorithm_class(run.config.algo), source / MODEL_FILE, env=run.venv,
                       device="cpu")
    model.tensorboard_log = str(run_dir / "tb")
    model.fused = run.config.learner == "fused"
    if isinstance(model, LyapunovPPO):  # the run's own settings, as its config.json says
        model.lyapunov = run.config.lyapunov
    model.set_random_seed(run.config.seed)
    return model


def _rows_up_to(path: Path, fields: tuple[str, ...], steps: int) -> list[dict[str, str]]:
    """The rows of the log ``path`` (its header starting with ``fields``: InputError naming
    the file otherwise) written up to ``steps``; a row whose step count is no integer is
    dropped."""
    rows = []
    for row in read_csv_rows(path, fields):
        with contextlib.suppress(ValueError):
            if int(row["timesteps"]) <= steps:
                rows.append(row)
    return rows


def _read_manifest(run_dir: Path) -> dict:
    path = run_dir / "manifest.json"
    return read_record(path, "run manifest") if path.exists() else {}
