"""Env types registered into LeRobot (importing this package registers them; no simulator is imported)."""

from lerobot_vla_ext.envs.libero import ENV_TYPE as LIBERO_ENV_TYPE
from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig
from lerobot_vla_ext.envs.memory_cue import ENV_TYPE as MEMORY_CUE_ENV_TYPE
from lerobot_vla_ext.envs.memory_cue import VlaExtMemoryCueEnvConfig
from lerobot_vla_ext.envs.metaworld import ENV_TYPE as METAWORLD_ENV_TYPE
from lerobot_vla_ext.envs.metaworld import VlaExtMetaworldEnvConfig, resolve_tasks

__all__ = [
    "LIBERO_ENV_TYPE",
    "MEMORY_CUE_ENV_TYPE",
    "METAWORLD_ENV_TYPE",
    "VlaExtLiberoEnvConfig",
    "VlaExtMemoryCueEnvConfig",
    "VlaExtMetaworldEnvConfig",
    "resolve_tasks",
]
