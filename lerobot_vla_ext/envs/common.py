"""What our env configs share: the robustness flags and the vector env of "pixels" + "agent_pos" envs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.envs.configs import _make_vec_env_cls
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_vla_ext.envs.wrappers import wrap_env_factories
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS
from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig


@dataclass
class RobustnessFields:
    """`--env.perturbation.*` (non-stationary observation signal) and `--env.action_rotation.*` (the env
    executes R_test^T a); both off by default. Mixed into an `EnvConfig` before it in the bases."""

    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    action_rotation: ActionRotationConfig = field(default_factory=ActionRotationConfig)


def pixels_agent_pos_features_map() -> dict[str, str]:
    """LeRobot keys of a "pixels" + "agent_pos" env's observations (as LeRobot's own MetaWorld env maps them)."""
    return {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}


def pixels_agent_pos_vector_env(config, n_envs: int, use_async_envs: bool) -> Callable[[list], gym.vector.VectorEnv]:
    """factories -> LeRobot's vector env of our "pixels" + "agent_pos" envs (4-D xyz + gripper actions),
    wrapped with the config's perturbation and action rotation (`config.perturbation`, `.action_rotation`)."""
    env_cls = wrap_env_factories(
        _make_vec_env_cls(use_async_envs, n_envs),
        config.perturbation,
        config.action_rotation,
        layout=ACTION_LAYOUTS["xyz_gripper"],
        image_keys=("pixels",),
        state_keys=("agent_pos",) if config.obs_type == "pixels_agent_pos" else (),
        fps=config.fps,
    )
    extra = {"context": "forkserver"} if use_async_envs and n_envs > 1 else {}
    return lambda factories: env_cls(factories, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, **extra)
