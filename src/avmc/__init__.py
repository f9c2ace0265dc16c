"""avmc: adaptive Virtual Model Control for a simulated Franka Panda."""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_ID = "avmc/PandaReach-v0"

if ENV_ID not in registry:
    # The passive checker re-validates every step (tests run Gymnasium's full checker instead);
    # the env itself refuses step() before reset(), so the order-enforcing wrapper is redundant.
    register(id=ENV_ID, entry_point="avmc.envs.reach:ReachEnv", disable_env_checker=True,
             order_enforce=False)
