"""Training runs: vectorised envs, PPO / Lyapunov PPO, run folders, checkpoints and resume.

A run folder holds::

    config.json        the resolved TrainConfig
    manifest.json      command, versions, git commit, seed, timings (updated as the run goes)
    status.json        {"state": "running" | "finished", "num_timesteps": N}
    curve.csv          one row per finished training episode
    evaluations.csv    one row per evaluation on held-out scenarios
    checkpoints/       model_<steps>.zip, vecnormalize_<steps>.pkl (at rollout boundaries)
    model.zip, vecnormalize.pkl   the final policy
    tb/                TensorBoard logs

A killed run continues from its last checkpoint with ``resume_run``: the step counter and the
learning curve continue from there (rows written after the checkpoint are dropped, the episodes
in flight are started afresh), so nothing is counted twice.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from avmc.envs.reach import ReachEnv
from avmc.experiments.evaluate import evaluate
from avmc.experiments.manifest import manifest
from avmc.experiments.metrics import SUCCESS_RADIUS_M
from avmc.llm.shaping import ShapedReward, clip_to_priors, prior_action_bounds
from avmc.rl.config import TrainConfig
from avmc.rl.lyapunov import LyapunovPPO, descent_violation, task_cost
from avmc.rl.policy import policy_from_model

CURVE_FIELDS = ("episode", "timesteps", "return", "final_error_m", "reach_time_s",
                "peak_force_n", "lyapunov_multiplier", "decrease_rate_batch")
EVAL_FIELDS = ("timesteps", "return", "final_error_m", "success_rate", "peak_force_n",
               "decrease_rate")


# ----------------------------------------------------------------------------- building blocks
def make_vec_env(config: TrainConfig, seed: int) -> VecEnv:
    """``n_envs`` Monitor-wrapped ReachEnvs in one process (cheaper than subprocesses here)."""
    env_kwargs = config.env.model_dump()

    def factory(rank: int):
        def init():
            env: gym.Env = Monitor(ReachEnv(**env_kwargs))  # Monitor: the raw eq. 9 return
            if config.guidance is not None:
                env = ShapedReward(env, config.guidance)
            env.reset(seed=seed + rank)
            env.action_space.seed(seed + rank)
            return env
        return init

    venv: VecEnv = DummyVecEnv([factory(i) for i in range(config.n_envs)])
    if config.normalize_observations or config.normalize_rewards:
        venv = VecNormalize(venv, norm_obs=config.normalize_observations,
                            norm_reward=config.normalize_rewards, gamma=config.gamma)
    return venv


def build_model(config: TrainConfig, venv: VecEnv, run_dir: Path) -> PPO:
    kwargs = dict(
        policy="MlpPolicy",
        env=venv,
        learning_rate=config.learning_rate,
        n_steps=config.rollout_steps // config.n_envs,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        policy_kwargs=dict(net_arch=dict(pi=list(config.hidden_units),
                                         vf=list(config.hidden_units)),
                           activation_fn=th.nn.Tanh, log_std_init=config.log_std_init),
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    if config.algo == "lyapunov-ppo":
        n_nodes = len(config.env.configuration.split("-"))
        return LyapunovPPO(**kwargs, n_nodes=n_nodes, lyapunov=config.lyapunov)
    return PPO(**kwargs)


def _write_json(path: Path, record: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)  # atomic: a kill never leaves half a file


def _csv_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def _rewrite_csv(path: Path, fields, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


class _CsvLog:
    def __init__(self, path: Path, fields) -> None:
        self.path, self.fields = path, fields
        if not path.exists():
            _rewrite_csv(path, fields, [])

    def append(self, row: dict) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow(row)


# ----------------------------------------------------------------------------- callbacks
class LearningCurve(BaseCallback):
    """Writes one curve.csv row per finished training episode (raw, unnormalised return)."""

    def __init__(self, path: Path, first_episode: int, timestep_s: float) -> None:
        super().__init__()
        self.log = _CsvLog(path, CURVE_FIELDS)
        self.episode = first_episode
        self.timestep_s = timestep_s

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self.peak = np.zeros(n)
        self.reach = np.full(n, math.nan)
        self.steps = np.zeros(n, dtype=int)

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


class Checkpointer(BaseCallback):
    """Saves model and normalisation statistics at rollout boundaries every ``every`` steps."""

    def __init__(self, run_dir: Path, every: int, last_saved: int) -> None:
        super().__init__()
        self.run_dir, self.every, self.last_saved = run_dir, every, last_saved

    def _on_rollout_start(self) -> None:
        if self.num_timesteps - self.last_saved >= self.every:
            save_checkpoint(self.model, self.run_dir)
            self.last_saved = self.num_timesteps

    def _on_step(self) -> bool:
        return True


class HeldOutEvaluation(BaseCallback):
    """Deterministic episodes on held-out scenarios every ``every`` steps (evaluations.csv)."""

    def __init__(self, run_dir: Path, config: TrainConfig, last_eval: int) -> None:
        super().__init__()
        self.log = _CsvLog(run_dir / "evaluations.csv", EVAL_FIELDS)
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
    if config.guidance is not None:
        policy = clip_to_priors(policy, *prior_action_bounds(config.guidance,
                                                             config.env.gain_box()))
    result = evaluate(policy, config.env.model_dump(), episodes, seed)
    satisfied = []
    if isinstance(model, LyapunovPPO):
        for trace in result.traces:
            raw_obs = trace.observations.astype(float)
            values = model.lyapunov_values(model.policy_observations(raw_obs))
            cost = task_cost(raw_obs[:-1], model.n_nodes, model.lyapunov)
            delta = descent_violation(values[:-1], values[1:], cost, model.lyapunov.descent_rate)
            satisfied.extend((delta <= 0.0).tolist())
    summary = result.summary
    return {
        "return": summary["return"]["mean"],
        "final_error_m": summary["final_error_m"]["mean"],
        "success_rate": summary["success_rate"]["mean"],
        "peak_force_n": summary["peak_force_n"]["mean"],
        "decrease_rate": float(np.mean(satisfied)) if satisfied else math.nan,
    }


# ----------------------------------------------------------------------------- runs
def save_checkpoint(model: PPO, run_dir: Path) -> None:
    folder = run_dir / "checkpoints"
    folder.mkdir(exist_ok=True)
    steps = model.num_timesteps
    model.save(folder / f"model_{steps}.zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(str(folder / f"vecnormalize_{steps}.pkl"))
    _write_json(run_dir / "status.json", {"state": "running", "num_timesteps": steps,
                                          "checkpoint": steps})


def latest_checkpoint(run_dir: Path) -> int | None:
    """Steps of the newest complete checkpoint (model and, if used, its normalisation)."""
    status_path = run_dir / "status.json"
    if not status_path.exists():
        return None
    return json.loads(status_path.read_text()).get("checkpoint")


def algorithm_class(algo: str) -> type[PPO]:
    return LyapunovPPO if algo == "lyapunov-ppo" else PPO


def train_run(
    run_dir: Path, config: TrainConfig, resume: bool = False, warm_start: Path | None = None
) -> dict:
    """Train (or continue) one run in ``run_dir``; returns its final status.

    ``warm_start``: a finished run folder whose policy, critics and normalisation statistics
    this run starts from (its own step count starts at 0).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(config.torch_threads)
    status_path = run_dir / "status.json"
    if status_path.exists():
        status = json.loads(status_path.read_text())
        if status["state"] == "finished":
            return status
        if not resume:
            raise ValueError(f"{run_dir} holds an unfinished run; continue it with --resume")
    _write_json(run_dir / "config.json", config.model_dump(mode="json"))

    checkpoint = latest_checkpoint(run_dir) if resume else None
    start_steps = checkpoint or 0
    seed = config.seed + 7919 * (start_steps // config.rollout_steps)  # fresh episodes on resume
    venv = make_vec_env(config, seed)
    if checkpoint is not None:
        folder = run_dir / "checkpoints"
        if (folder / f"vecnormalize_{checkpoint}.pkl").exists():
            venv = VecNormalize.load(str(folder / f"vecnormalize_{checkpoint}.pkl"), venv.venv)
        model = algorithm_class(config.algo).load(folder / f"model_{checkpoint}.zip", env=venv,
                                                  device="cpu")
        model.set_random_seed(seed)
        # the curve continues from the checkpoint: drop rows written after it
        rows = [r for r in _csv_rows(run_dir / "curve.csv") if int(r["timesteps"]) <= checkpoint]
        _rewrite_csv(run_dir / "curve.csv", CURVE_FIELDS, rows)
        evals = [r for r in _csv_rows(run_dir / "evaluations.csv")
                 if int(r["timesteps"]) <= checkpoint]
        _rewrite_csv(run_dir / "evaluations.csv", EVAL_FIELDS, evals)
        first_episode = len(rows)
        last_eval = int(evals[-1]["timesteps"]) if evals else 0
    else:
        for stale in ("curve.csv", "evaluations.csv"):
            (run_dir / stale).unlink(missing_ok=True)
        if warm_start is not None:
            model, venv = _warm_start(Path(warm_start), config, venv, run_dir)
        else:
            model = build_model(config, venv, run_dir)
        first_episode, last_eval = 0, 0
    previous = _read_manifest(run_dir)
    wall_before = previous.get("wall_time_s", 0.0) if checkpoint is not None else 0.0
    timestep = venv.unwrapped.envs[0].unwrapped.scene.timestep_s
    callbacks = CallbackList([
        LearningCurve(run_dir / "curve.csv", first_episode, timestep),
        Checkpointer(run_dir, config.checkpoint_every, start_steps),
        HeldOutEvaluation(run_dir, config, last_eval),
        Progress(config.total_steps, f"{config.algo} {config.env.configuration} "
                                     f"seed {config.seed}"),
    ])
    start = time.perf_counter()
    warm = str(warm_start) if warm_start is not None else previous.get("warm_start")
    _write_json(run_dir / "manifest.json", manifest(
        config.seed, wall_before, resumed_from=checkpoint, state="running", warm_start=warm))
    model.learn(total_timesteps=max(config.total_steps - start_steps, 1), callback=callbacks,
                reset_num_timesteps=checkpoint is None, tb_log_name=config.algo)
    wall = wall_before + time.perf_counter() - start
    model.save(run_dir / "model.zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(str(run_dir / "vecnormalize.pkl"))
    steps = int(model.num_timesteps)
    _write_json(run_dir / "manifest.json", manifest(
        config.seed, wall, resumed_from=checkpoint, state="finished", num_timesteps=steps,
        warm_start=warm,
        steps_per_s=(steps - start_steps) / max(time.perf_counter() - start, 1e-9)))
    status = {"state": "finished", "num_timesteps": steps, "checkpoint": latest_checkpoint(run_dir)}
    _write_json(status_path, status)
    venv.close()
    return status


def _warm_start(source: Path, config: TrainConfig, venv: VecEnv, run_dir: Path):
    """(model, venv) continuing from the finished run in ``source``."""
    if not (source / "model.zip").exists():
        raise ValueError(f"cannot warm-start from {source}: it holds no finished model.zip")
    if (source / "vecnormalize.pkl").exists() and isinstance(venv, VecNormalize):
        venv = VecNormalize.load(str(source / "vecnormalize.pkl"), venv.venv)
    model = algorithm_class(config.algo).load(source / "model.zip", env=venv, device="cpu")
    model.tensorboard_log = str(run_dir / "tb")
    model.set_random_seed(config.seed)
    return model, venv


def _read_manifest(run_dir: Path) -> dict:
    path = run_dir / "manifest.json"
    return json.loads(path.read_text()) if path.exists() else {}


def load_run_config(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{run_dir} is not a training run (no config.json)")
    return TrainConfig(**json.loads(path.read_text()))
