"""LeRobot's LIBERO env with our perturbations, registered as ``--env.type=vla_ext_libero``.

Everything of LeRobot's ``--env.type=libero`` works unchanged (it is a subclass; the env building is
LeRobot's ``create_libero_envs``, given a vector-env class that wraps each sub-env). Added flags:

    --env.perturbation.kind=cosine|sine|cosine_sine   images of both cameras and the 8-D state the policy
                                                      sees (eef pos, eef axis-angle, gripper qpos)
    --env.action_rotation.mode=z|xyz|uniform          the env executes R_test^T a on [dx, dy, dz, rotvec, gripper]
    --env.init_state_offset=K                         episode k starts from LIBERO's initial state K + k, not k

LIBERO itself (hf-libero and its assets) is needed only when envs are created.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.envs.configs import EnvConfig, LiberoEnv, _make_vec_env_cls

from lerobot_vla_ext.checks import check_number
from lerobot_vla_ext.envs.common import RobustnessFields
from lerobot_vla_ext.envs.wrappers import wrap_env_factories
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS

ENV_TYPE = "vla_ext_libero"
# Raw LIBERO observation paths whose concatenation LeRobot's LiberoProcessorStep turns into observation.state.
STATE_KEYS = ("robot_state/eef/pos", "robot_state/eef/quat", "robot_state/gripper/qpos")
INIT_STATES_PER_TASK = 50  # LIBERO's fixed initial states of each task (its benchmark's init files)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class VlaExtLiberoEnvConfig(RobustnessFields, LiberoEnv):
    """LeRobot's `LiberoEnv` plus `perturbation`, `action_rotation` (both off by default) and
    `init_state_offset`."""

    init_state_offset: int = field(
        default=0,
        metadata={
            "help": "The first of LIBERO's fixed initial states the episodes start from: episode k of a task starts "
            f"from state init_state_offset + k (LeRobot's own order, 0, 1, 2, ... at 0; states are taken modulo the "
            f"task's {INIT_STATES_PER_TASK}). For evaluating on the states a dataset was made from (lerobot-vla-data "
            "libero takes 49, 48, ...), e.g. 40 with 10 episodes for states 40-49."
        },
    )

    def __post_init__(self):
        super().__post_init__()
        check_number("--env.init_state_offset", self.init_state_offset, 0, INIT_STATES_PER_TASK - 1, integer=True)

    def wrapped_env_cls(self, use_async_envs: bool, n_envs: int):
        """LeRobot's vector-env class for these options, wrapping each sub-env with the active wrappers."""
        env_cls = wrap_env_factories(
            _make_vec_env_cls(use_async_envs, n_envs),
            self.perturbation,
            self.action_rotation,
            layout=ACTION_LAYOUTS["xyz_rotvec_gripper"],
            image_keys=("pixels",),
            state_keys=STATE_KEYS if self.obs_type == "pixels_agent_pos" else (),
            fps=self.fps,
        )
        offset = self.init_state_offset
        if not offset:
            return env_cls

        def shifted(factory: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
            def make() -> gym.Env:
                env = factory()  # LeRobot's LiberoEnv, tied to state episode_index (+ n_envs at each reset)
                env.init_state_id += offset
                return env

            return make

        return lambda factories, *args, **kwargs: env_cls([shifted(f) for f in factories], *args, **kwargs)

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        from lerobot.envs.libero import create_libero_envs

        return create_libero_envs(
            task=self.task,
            n_envs=n_envs,
            camera_name=self.camera_name,
            init_states=self.init_states,
            gym_kwargs=self.gym_kwargs,
            env_cls=self.wrapped_env_cls(use_async_envs, n_envs),
            control_mode=self.control_mode,
            episode_length=self.episode_length,
            camera_name_mapping=self.camera_name_mapping,
            is_libero_plus=self.is_libero_plus,
        )
