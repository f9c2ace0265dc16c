"""avmc: adaptive Virtual Model Control for a simulated Franka Panda.

The public API, bottom layer first (docs/design.md has the data flow):

* robot:      :class:`Scenario`, :func:`sample_scenarios`, :class:`ScenarioDistribution`
* control:    :class:`NodeConfiguration`, :class:`GainBox`, :class:`VMCGains`,
              :class:`VirtualModelController`, :class:`NodeReferences`, :class:`EnergyTank`
* envs:       ``ENV_ID`` (``gymnasium.make(avmc.ENV_ID)``), :class:`ReachEnv`,
              :class:`EnvConfig`, :class:`ObservationLayout`
* evaluation: :func:`evaluate`, :class:`Evaluation`, :func:`run_episode`, :class:`Summary`
* rl, llm, experiments (imported on first use, they load torch and the sentence encoder):
  :class:`TrainConfig`, :func:`train_run`, :class:`LyapunovPPO`, :func:`load_policy`,
  :class:`Guidance`, :func:`make_advisor`, :class:`Study`, :func:`resolve_controller`

Bad user input raises :class:`InputError` (a ``ValueError``).
"""

from importlib import import_module as _import_module

from gymnasium.envs.registration import register as _register
from gymnasium.envs.registration import registry as _registry

from avmc import _headless  # noqa: F401 - before MuJoCo is imported
from avmc.control.configuration import NodeConfiguration
from avmc.control.gains import GainBox, VMCGains
from avmc.control.passivity import EnergyTank
from avmc.control.references import NodeReferences
from avmc.control.vmc import VirtualModelController
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import EnvConfig, ReachEnv
from avmc.errors import InputError
from avmc.evaluation.episode import run_episode
from avmc.evaluation.evaluate import Evaluation, evaluate
from avmc.evaluation.stats import Summary
from avmc.robot.scenario import Scenario, ScenarioDistribution, sample_scenarios

__version__ = "0.1.0"

ENV_ID = "avmc/PandaReach-v1"

# name -> module, for what is imported on first use (torch, the sentence encoder)
_LAZY = {
    "TrainConfig": "avmc.rl.config",
    "train_run": "avmc.rl.train",
    "LyapunovPPO": "avmc.rl.lyapunov",
    "load_policy": "avmc.rl.policy",
    "Guidance": "avmc.llm.guidance",
    "make_advisor": "avmc.llm.advisors",
    "Study": "avmc.experiments.study",
    "resolve_controller": "avmc.experiments.controllers",
}

__all__ = [
    "ENV_ID", "EnergyTank", "EnvConfig", "Evaluation", "GainBox", "InputError",
    "NodeConfiguration", "NodeReferences", "ObservationLayout", "ReachEnv", "Scenario",
    "ScenarioDistribution", "Summary", "VMCGains", "VirtualModelController", "evaluate",
    "run_episode", "sample_scenarios", *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        try:
            module = _import_module(_LAZY[name])
        except ImportError as err:  # an install without the extra: say which one
            from avmc.errors import missing_extra

            extra = missing_extra(err)
            if extra is None:
                raise
            raise ModuleNotFoundError(f"avmc.{name} {extra.removeprefix('this ')}",
                                      name=err.name) from None
        return getattr(module, name)
    raise AttributeError(f"module 'avmc' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The public names (``__all__``), the subpackages already imported and the dunders."""
    modules = {n for n, v in globals().items() if type(v).__name__ == "module"
               and not n.startswith("_")}
    return sorted({*__all__, *modules, *(n for n in globals() if n.startswith("__"))})


if ENV_ID not in _registry:
    # No max_episode_steps: the env truncates its own episodes where its settings say
    # (ReachEnv.max_episode_steps: episode_steps / control_every env steps), which a fixed
    # TimeLimit would contradict for any other episode_steps or control_every. The env itself
    # refuses step() before reset(), so the order-enforcing wrapper is redundant.
    _register(id=ENV_ID, entry_point="avmc.envs.reach:ReachEnv", order_enforce=False)
