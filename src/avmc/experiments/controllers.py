"""Controllers by name: a fixed-gain baseline, a gain file, or trained runs (one per seed).

:func:`resolve_controller` turns what a user types after ``--controller`` into policy factories
and the environment they are evaluated in. A trained policy is evaluated in the environment it
was trained in (its run's ``env`` settings: gain ranges and scale, reading, obstacles, ...); the
user's :class:`~avmc.envs.config.EnvChoice` (e.g. the torque limit or the safety filter) changes
those, in the order envs/config.py writes down.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError
from avmc.evaluation.episode import Policy
from avmc.evaluation.fixed_gains import (
    FIXED_CONTROLLERS,
    fixed_gain_factory,
    gain_file_configuration,
)

__all__ = ["ResolvedController", "is_trained", "resolve_controller"]

PolicyFactory = Callable[[ReachEnv], Policy]


@dataclass(frozen=True)
class ResolvedController:
    """Policy factories (one per trained seed, or one), their descriptions and the env."""

    name: str
    factories: list[PolicyFactory]
    described: list[dict]
    env: EnvConfig

    @property
    def algo(self) -> str | None:
        return self.described[0].get("algo")

    @property
    def notes(self) -> list[str]:
        """What a user should know about how the controller is evaluated."""
        return [note for d in self.described for note in d.get("notes", [])]

    @property
    def label(self) -> str:
        """A short name for tables: the baseline's name, or ``algo (folder)``."""
        if self.name in FIXED_CONTROLLERS or self.algo is None:
            return self.name
        return f"{self.algo} ({Path(self.name).name})"


def is_trained(name: str) -> bool:
    """Whether ``name`` points to a training run folder or a model file."""
    path = Path(name)
    return bool(name.strip()) and name not in FIXED_CONTROLLERS and (
        path.is_dir() or path.suffix == ".zip")


def resolve_controller(name: str, choice: EnvChoice | None = None,
                       normalisation: str | None = None, guidance=None) -> ResolvedController:
    """The controller called ``name`` in the env ``choice`` makes of the defaults (a baseline)
    or of a trained run's own settings; a trained run's configuration must match the chosen
    one, if any. ``normalisation``: a trained policy's VecNormalize file, or ``"none"``
    (raw observations); a bare zip without one beside it is refused without it.
    ``guidance``: the Guidance a conditioned policy serves, or a function of the env giving
    it (None: none given; only a conditioned policy takes one)."""
    choice = choice or EnvChoice()
    wanted = guidance if callable(guidance) else (lambda _env: guidance)
    if not name.strip():
        raise InputError("no controller named: give hand-tuned, best-fixed, a fixed-gain JSON "
                         "file or a training run folder / model .zip")
    if not is_trained(name):
        if choice.configuration is None and name not in FIXED_CONTROLLERS and Path(name).is_file():
            choice = replace(choice, configuration=gain_file_configuration(Path(name)))
        env = choice.apply()
        if wanted(env) is not None:
            raise InputError(f"{name} is a fixed-gain controller: it reads no --task or "
                             f"--guidance (a policy trained with avmc train --conditioned does)")
        factory, described = fixed_gain_factory(name, env)
        return ResolvedController(name, [factory], [described], env)
    from avmc.rl.run import TrainedRun, unfinished_seeds

    factories, described, trained_env = [], [], None
    runs = TrainedRun.open_all(Path(name), normalisation)
    unfinished = unfinished_seeds(Path(name))
    for run in runs:
        env = run.env
        if run.recorded and choice.configuration not in (None, env.configuration):
            raise InputError(f"{run.path} was trained on {env.configuration}, not on "
                             f"{choice.configuration}")
        if trained_env is not None and env != trained_env:
            raise InputError(f"the policies under {name} were trained in different "
                             f"environments; evaluate them one by one")
        trained_env = env
        run.check_env(choice.apply(env))
        statistics = run.normalisation_path
        if statistics is None and not run.recorded and normalisation is None:
            raise InputError(
                f"{run.model_path} has no training config and no vecnormalize.pkl (or "
                f"{run.model_path.stem}_vecnormalize.pkl) beside it: give --vecnormalize FILE "
                f"(the statistics it was trained with) or --vecnormalize none (it was trained "
                f"on raw observations)")
        if run is runs[0]:  # one text, read once, for every seed
            served = wanted(choice.apply(env))
        policy = run.policy(guidance=served)
        factories.append(lambda _, p=policy: p)
        described.append({"controller": str(run.path), "algo": run.algo,
                          "normalisation": None if statistics is None else str(statistics),
                          "notes": run.shortfall(),
                          **({"guidance": served.model_dump(mode="json")} if served else {})})
    budgets = {run.folder.name: run.model_steps() for run in runs}
    if len(set(budgets.values())) > 1:
        described[0]["notes"].append(
            f"{name}: the seeds pooled stand at different budgets (steps: "
            f"{', '.join(f'{k} {v}' for k, v in budgets.items())})")
    if unfinished:
        described[0]["notes"].append(
            f"{name}: pooled {len(runs)} finished seed(s); not yet finished, left out: "
            f"{', '.join(p.name for p in unfinished)}")
    return ResolvedController(name, factories, described, choice.apply(trained_env))
