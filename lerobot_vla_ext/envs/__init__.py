"""Env types registered into LeRobot (importing this package registers them; no simulator is imported)."""

from lerobot_vla_ext.envs.metaworld import ENV_TYPE as METAWORLD_ENV_TYPE
from lerobot_vla_ext.envs.metaworld import VlaExtMetaworldEnvConfig, resolve_tasks

__all__ = ["METAWORLD_ENV_TYPE", "VlaExtMetaworldEnvConfig", "resolve_tasks"]
