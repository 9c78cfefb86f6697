"""hwysim as Gymnasium environments (optional extra `gym`: pip install "hwysim[gym]").

    import gymnasium, hwysim.gym
    env = gymnasium.make("hwysim/Highway-v0")                       # HighwayEnv, one environment
    envs = gymnasium.make_vec("hwysim/Highway-v0", num_envs=256)     # HighwayVectorEnv, one BatchSim
    # or directly: hwysim.gym.HighwayVectorEnv(num_envs=256, config=hwysim.gym.EnvConfig(...))

Importing this package registers "hwysim/Highway-v0" (also reachable as gymnasium.make("hwysim.gym:hwysim/Highway-v0")
without importing it first). Configuration: hwysim.gym.config; rewards: hwysim.gym.core.
"""
from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - the extra is not installed
    raise ImportError('hwysim.gym needs gymnasium >= 1.0: pip install "hwysim[gym]"') from exc

from hwysim.gym.config import EGO_FIELDS, META_ACTIONS, OBJECT_FIELDS, OBSERVATION_KEYS, EnvConfig, RewardWeights
from hwysim.gym.env import HighwayEnv
from hwysim.gym.vector import HighwayVectorEnv

ENV_ID = "hwysim/Highway-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="hwysim.gym.env:HighwayEnv",
                       vector_entry_point="hwysim.gym.vector:HighwayVectorEnv")

__all__ = ["ENV_ID", "EGO_FIELDS", "META_ACTIONS", "OBJECT_FIELDS", "OBSERVATION_KEYS", "EnvConfig", "HighwayEnv",
           "HighwayVectorEnv", "RewardWeights"]
