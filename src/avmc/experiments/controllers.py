"""Controllers by name: a fixed-gain baseline, a gain file, or trained runs (one per seed).

:func:`resolve_controller` turns what a user types after ``--controller`` into policy factories
and the environment settings they are evaluated in. A trained policy is evaluated in the
environment it was trained in (its run's ``env`` settings: gain ranges and scale, reading,
obstacles, ...); ``overrides`` (e.g. the torque limit or the safety filter) may change those.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from avmc.envs.reach import EnvConfig, ReachEnv
from avmc.envs.readings import reading_of
from avmc.errors import InputError
from avmc.evaluation.episode import Policy
from avmc.evaluation.fixed_gains import FIXED_CONTROLLERS, fixed_gain_factory

__all__ = ["ResolvedController", "is_trained", "resolve_controller"]

PolicyFactory = Callable[[ReachEnv], Policy]


@dataclass(frozen=True)
class ResolvedController:
    """Policy factories (one per trained seed, or one), their descriptions and the env."""

    name: str
    factories: list[PolicyFactory]
    described: list[dict]
    env_config: dict = field(default_factory=dict)

    @property
    def algo(self) -> str | None:
        return self.described[0].get("algo")

    @property
    def label(self) -> str:
        """A short name for tables: the baseline's name, or ``algo (folder)``."""
        if self.name in FIXED_CONTROLLERS or self.algo is None:
            return self.name
        return f"{self.algo} ({Path(self.name).name})"


def is_trained(name: str) -> bool:
    """Whether ``name`` points to a training run folder or a model file."""
    path = Path(name)
    return name not in FIXED_CONTROLLERS and (path.is_dir() or path.suffix == ".zip")


def resolve_controller(name: str, configuration: str | None = None,
                       overrides: dict | None = None) -> ResolvedController:
    """The controller called ``name``; ``configuration`` is required to match a trained run's
    and chooses the baseline's (default 4-6-E); ``overrides`` change env settings."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    if not is_trained(name):
        env = EnvConfig(**{**overrides, "configuration": configuration or "4-6-E"})
        factory, described = fixed_gain_factory(name, env.configuration,
                                                reading_of(env.model_dump()))
        return ResolvedController(name, [factory], [described], env.model_dump(mode="json"))
    from avmc.rl.policy import load_policy, trained_run_folders

    factories, described, env_config = [], [], None
    for item in trained_run_folders(Path(name)):
        policy, config = load_policy(item)
        trained_env = config.get("env", {})
        trained_on = trained_env.get("configuration", "4-6-E")
        if configuration is not None and trained_on != configuration:
            raise InputError(f"{item} was trained on {trained_on}, not on {configuration}")
        if env_config is not None and trained_env != env_config:
            raise InputError(f"the policies under {name} were trained in different "
                             f"environments; evaluate them one by one")
        env_config = trained_env
        factories.append(lambda env, p=policy: p)
        described.append({"controller": str(item), "algo": config.get("algo")})
    env = EnvConfig(**{**env_config, **overrides})
    return ResolvedController(name, factories, described, env.model_dump(mode="json"))

