"""Training configuration: the paper's PPO settings as defaults, overridable from TOML or YAML."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from avmc.envs.reach import EnvConfig
from avmc.errors import InputError, validation_message
from avmc.llm.conditioning import GuidanceDistribution
from avmc.llm.guidance import Guidance
from avmc.rl.lyapunov import LyapunovSettings

__all__ = ["Algorithm", "ConditioningSettings", "TrainConfig", "build_config", "initial_action",
           "read_overrides", "whole_rollouts"]

Algorithm = Literal["ppo", "lyapunov-ppo"]


MAX_TOTAL_STEPS = 10**9  # days of training on this machine per run: more is a typo


class ConditioningSettings(BaseModel):
    """A conditioned run (``avmc train --conditioned``): the Guidance its episodes draw, and its
    start (experiments/conditioned.py): the shaped optima of ``start_guidances`` sampled
    Guidances, picked from one pool of constant gains that CMA-ES searches found for the
    anchor Guidances (``start_trials`` trials x ``start_episodes`` training scenarios each),
    distilled into the policy by ``start_fit_steps`` steps of regression."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    distribution: GuidanceDistribution = GuidanceDistribution()
    start_trials: int = Field(30, ge=1)
    start_episodes: int = Field(24, ge=1)
    start_guidances: int = Field(512, ge=1)
    start_fit_steps: int = Field(10_000, ge=0)
    start_seed: int = Field(1, ge=0)  # the pool's search (one pool for every training seed)


class TrainConfig(BaseModel):
    """Everything a training run depends on (written to the run folder as config.json)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    algo: Algorithm = "ppo"
    env: EnvConfig = EnvConfig()
    # 500 episodes x 600 steps; 0 only for a conditioned run: its distilled start, no PPO
    total_steps: int = Field(300_000, ge=0, le=MAX_TOTAL_STEPS)
    seed: int = Field(0, ge=0)
    # PPO, the paper's Table 1; "rollout_steps" is per update, whatever the number of envs.
    learning_rate: float = Field(3e-4, gt=0)
    # "constant" (the paper's) or "linear": decayed to 0 over the run (CleanRL's anneal_lr)
    learning_rate_schedule: Literal["constant", "linear"] = "constant"
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    rollout_steps: int = Field(2048, ge=1)
    batch_size: int = Field(256, ge=1)
    n_epochs: int = Field(10, ge=1)
    hidden_units: tuple[Annotated[int, Field(ge=1)], ...] = Field((128, 128), min_length=1)
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    # initial action std exp(-2.5) = 0.08 (about +-19 % on a log-scaled gain); SB3's 1 saturates
    # the box, and more noise drifts a policy away from good gains (docs/training.md)
    log_std_init: float = Field(-2.5, ge=-10, le=2)
    # exploration: i.i.d. Gaussian noise per step (False) or generalized state-dependent
    # exploration (gSDE, Raffin et al. 2022), its noise redrawn every sde_sample_freq steps
    use_sde: bool = False
    sde_sample_freq: int = Field(-1, ge=-1)
    # where the policy's mean action starts (the action net's bias; its weights start near 0):
    # "best-fixed" (the shipped best constant gains of the configuration and reading: a
    # residual policy around the strongest baseline), "zero" (SB3's action 0), or numbers in
    # [-1, 1] in the action layout
    initial_action: Literal["best-fixed", "zero"] | tuple[float, ...] = "best-fixed"
    # engineering
    # "fused": SB3's PPO with its update compiled as one JAX program and a NumPy rollout
    # (rl/fused.py, ~3x faster); "sb3": SB3's own loops (the same algorithm, for comparison)
    learner: Literal["fused", "sb3"] = "fused"
    n_envs: int = Field(8, ge=1)
    normalize_observations: bool = True
    normalize_rewards: bool = True
    torch_threads: int = Field(1, ge=1)
    checkpoint_every: int = Field(51_200, ge=1)
    eval_every: int = Field(51_200, ge=1)
    eval_episodes: int = Field(5, ge=1)
    lyapunov: LyapunovSettings = LyapunovSettings()
    guidance: Guidance | None = None  # the advisor's reward shaping and gain priors (eq. 11)
    # a conditioned policy (llm/conditioning.py): each episode draws its Guidance from this
    # distribution, the policy reads it in its observation; None: one Guidance (or none) for all
    conditioning: ConditioningSettings | None = None
    # the policy reads ``guidance`` in its observation, as a conditioned policy does: a
    # conditioned policy fine-tuned for one text (``avmc refine --start RUN``)
    observe_guidance: bool = False

    @model_validator(mode="after")
    def _one_kind_of_guidance(self) -> TrainConfig:
        if self.conditioning is not None and self.guidance is not None:
            raise ValueError("a conditioned run draws its Guidance per episode: give "
                             "conditioning or guidance, not both")
        if self.observe_guidance and self.guidance is None:
            raise ValueError("observe_guidance needs a guidance to observe")
        if self.total_steps == 0 and self.conditioning is None:
            raise ValueError("total_steps must be >= 1 (0 is a conditioned run's distilled "
                             "start alone)")
        return self

    @model_validator(mode="after")
    def _initial_action_fits(self) -> TrainConfig:
        action = self.initial_action
        if not isinstance(action, str):
            n = self.env.gain_box().action_dim
            if len(action) != n or not all(-1.0 <= a <= 1.0 for a in action):
                raise ValueError(f"initial_action must be {n} numbers in [-1, 1] for "
                                 f"{self.env.configuration}, got {list(action)}")
        return self

    @model_validator(mode="after")
    def _divisible(self) -> TrainConfig:
        if self.rollout_steps % self.n_envs:
            raise ValueError(f"rollout_steps ({self.rollout_steps}) must be a multiple of "
                             f"n_envs ({self.n_envs})")
        if self.rollout_steps % self.batch_size:
            raise ValueError(f"rollout_steps ({self.rollout_steps}) must be a multiple of "
                             f"batch_size ({self.batch_size})")
        return self


def read_overrides(path: Path) -> dict[str, Any]:
    """Key-value overrides from a TOML (.toml) or YAML (.yaml/.yml) file."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"config file {path} is a folder, not a file")
    if not path.is_file():
        raise InputError(f"config file {path} does not exist")
    if path.suffix not in (".toml", ".yaml", ".yml"):
        raise InputError(f"config file {path} must end in .toml, .yaml or .yml")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is no setting
        if path.suffix == ".toml":
            data = tomllib.loads(text)
        else:
            data = yaml.load(text, Loader=_UniqueKeyLoader) or {}
    except UnicodeDecodeError:
        raise InputError(f"config file {path} is not text (UTF-8)") from None
    except (ValueError, yaml.YAMLError, RecursionError) as err:  # ValueError: TOML's
        # decode errors, and an integer of more than 4300 digits (TOML and YAML alike)
        reason = " ".join(str(err).split(";")[0].split())[:200] or type(err).__name__
        raise InputError(f"config file {path} is not valid: {reason}") from None
    if not isinstance(data, dict):
        raise InputError(f"config file {path} must hold a table of settings")
    for table in ("env", "lyapunov", "guidance"):
        if table in data and data[table] is None:  # YAML's `env:` with nothing under it
            data = {k: v for k, v in data.items() if k != table}
        if table in data and not isinstance(data[table], dict):
            raise InputError(f"config file {path}: {table} must be a table of settings "
                             f"(e.g. [{table}] in TOML), got {data[table]!r}")
    return data


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (as TOML does) and a key
    that is not a name (``1: 2``, ``? [a, b]``: TOML's keys are always strings)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, str):
                got = {yaml.SequenceNode: "a list", yaml.MappingNode: "a table"}.get(
                    type(key_node), repr(key)[:60])
                raise yaml.constructor.ConstructorError(
                    None, None, f"a setting's name must be a word, got {got}", key_node.start_mark)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"found the key {key!r} twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def initial_action(config: TrainConfig) -> np.ndarray | None:
    """The action the policy starts at (None: SB3's own initialisation, action 0)."""
    if config.initial_action == "zero":
        return None
    if config.initial_action == "best-fixed":
        from avmc.evaluation.fixed_gains import fixed_gain_action, load_fixed_gains

        env = config.env
        record = load_fixed_gains(None, env.configuration, env.reading)
        return fixed_gain_action(record, env.gain_box(), "best-fixed")
    return np.asarray(config.initial_action, dtype=float)


def whole_rollouts(total_steps: int, rollout_steps: int, parts: int = 1) -> list[int]:
    """The steps a budget of ``total_steps`` trains, in ``parts`` (refinement stages): PPO
    learns from whole rollouts, so it is ceil(total_steps / rollout_steps) rollouts, at least
    one a part, dealt as evenly as they go (the later parts take one more)."""
    if parts < 1:
        raise InputError(f"stages must be >= 1, got {parts}")
    rollouts = max(-(-total_steps // rollout_steps), parts)
    return [(rollouts // parts + (k >= parts - rollouts % parts)) * rollout_steps
            for k in range(parts)]


def build_config(overrides: dict[str, Any], source: str | None = None) -> TrainConfig:
    """Validate overrides; errors name the offending key (and ``source``, the file). The step
    budget becomes whole rollouts (:func:`whole_rollouts`), what SB3 would train anyway, so
    that config.json, status.json and the progress line say what is trained."""
    try:
        config = TrainConfig(**overrides)
        whole = whole_rollouts(config.total_steps, config.rollout_steps)[0]
        if whole != config.total_steps and config.total_steps > 0:
            config = TrainConfig(**{**overrides, "total_steps": whole})
        return config
    except ValidationError as err:
        what = "training config" + (f" in {source}" if source else "")
        raise InputError(validation_message(err, what)) from None
