"""Swarm collision-avoidance environments (importable as ``code_torchrl.envs``).

Importing this package also registers the Gymnasium id ``"CoDeSwarm-v0"`` (see
:mod:`code_torchrl.envs.gym_wrapper`); registration is idempotent.
"""
from .rules import REWARD_MODES, SwarmState, TaskRules, register_reward_mode
from .specs import METRIC_KEYS
from .swarm import SwarmAvoidanceEnv

GYM_ID = "CoDeSwarm-v0"


def register_gym() -> None:
    """Register ``"CoDeSwarm-v0"`` with Gymnasium once (no-op when already registered)."""
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ID, entry_point="code_torchrl.envs.gym_wrapper:CoDeSwarmGymEnv")


try:  # gymnasium is a dependency, but the simulator itself does not need it
    register_gym()
except ImportError:  # pragma: no cover
    pass

__all__ = ["GYM_ID", "METRIC_KEYS", "REWARD_MODES", "SwarmAvoidanceEnv", "SwarmState", "TaskRules", "register_gym",
           "register_reward_mode"]
