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

from lerobot_vla_ext.envs.common import register_gym_envs  # noqa: E402

register_gym_envs()  # gym ids lerobot_policy_vla_ext/<name>-v0, which our env configs' sim_settings() name
