"""MetaWorld at a chosen resolution and camera, registered into LeRobot as ``--env.type=vla_ext_metaworld``.

LeRobot's built-in ``metaworld`` env always renders 480x480 from ``corner2``. Policies trained on our
datasets (``lerobot_vla_ext.data.metaworld``, e.g. 64x64) must be evaluated on the inputs they were trained
on, so this env type renders at ``observation_height`` x ``observation_width`` from ``camera_name``. The
dataset maker rolls its experts out in this same gym env, so dataset frames and eval observations share
resolution, camera, orientation and feature keys by construction:

    "pixels"    -> observation.image  (H, W, 3) uint8
    "agent_pos" -> observation.state  (4,)      float: end-effector xyz + gripper opening
    action                            (4,)      float in [-1, 1]: [dx, dy, dz, gripper]

Usage:
    lerobot-eval --policy.path=outputs/train/.../pretrained_model \
        --env.type=vla_ext_metaworld --env.task=push-v3 --env.observation_height=64 --env.observation_width=64

Robustness tests (`lerobot_vla_ext.envs.wrappers`): ``--env.perturbation.kind=cosine|sine|cosine_sine`` adds
the non-stationary signal to the image and state (``--env.perturbation.modalities='[image]'``, ``.std``,
``.per_dim``, ``.seed`` ...); ``--env.action_rotation.mode=z|xyz|uniform`` executes R_test^T a.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number, require_extra
from lerobot_vla_ext.envs.common import (
    RobustnessFields,
    gym_sim_settings,
    pixels_agent_pos_features_map,
    with_robustness,
)

ENV_TYPE = "vla_ext_metaworld"
CAMERAS = ("corner", "corner2", "corner3", "topview", "behindGripper", "gripperPOV")
MIN_IMAGE_SIZE = 8


def _metaworld_tables() -> tuple[dict[str, str], dict[str, list[str]]]:
    """(task -> language description, group -> tasks) from LeRobot's MetaWorld tables (imports MuJoCo)."""
    require_extra("metaworld", "metaworld", "The vla_ext_metaworld env")
    import metaworld.env_dict
    from lerobot.sim.integrations.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS

    groups = dict(DIFFICULTY_TO_TASKS)
    groups["MT10"] = list(metaworld.env_dict.MT10_V3)
    groups["MT50"] = list(TASK_DESCRIPTIONS)
    return TASK_DESCRIPTIONS, groups


def resolve_tasks(spec: str, flag: str = "--env.task") -> list[str]:
    """Expand a task spec into MetaWorld task names, in order, without duplicates.

    ``spec`` is a comma list whose items are task names (``push-v3``; LeRobot's ``metaworld-`` prefix is
    accepted) or groups: ``MT10``, ``MT50`` and LeRobot's difficulty groups (``easy``, ``medium``, ``hard``,
    ``very_hard``). Unknown items raise ``ConfigError`` naming ``flag`` and listing what is valid.
    """
    descriptions, groups = _metaworld_tables()
    tasks: list[str] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        name = item.removeprefix("metaworld-")
        if name in groups:
            tasks.extend(groups[name])
        elif name in descriptions:
            tasks.append(name)
        else:
            raise ConfigError(
                f"Unknown MetaWorld task or group {item!r} in `{flag}`={spec!r}. Valid groups: "
                f"{sorted(groups)}; valid tasks: {sorted(descriptions)}."
            )
    if not tasks:
        raise ConfigError(f"`{flag}`={spec!r} names no MetaWorld task. Give a task such as 'push-v3' or a group.")
    return list(dict.fromkeys(tasks))


ENV_FLAGS = ("--env.camera_name", "--env.observation_height", "--env.observation_width")


def validate_render_options(camera_name: str, height: int, width: int, flags: tuple[str, str, str] = ENV_FLAGS) -> None:
    """Camera and image size, errors named by `flags` (the env's flags, or a maker's)."""
    check_choice(flags[0], camera_name, CAMERAS)
    for flag, value in zip(flags[1:], (height, width), strict=True):
        check_number(f"{flag} (pixels)", value, MIN_IMAGE_SIZE, integer=True)


def make_gym_env(task: str, robustness: dict | None = None, fps: float | None = None, **kwargs: Any) -> gym.Env:
    """One MetaWorld gym env at the requested resolution (LeRobot's env class, rendered at that size), with
    the robustness wrappers `robustness` asks for (the entry point of our gym id, `envs.common`)."""
    from lerobot_vla_ext.envs.metaworld_gym import ResizedMetaworldEnv

    env = ResizedMetaworldEnv(task=task, **kwargs)
    return with_robustness(env, robustness, obs_type=env.obs_type, fps=fps)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class VlaExtMetaworldEnvConfig(RobustnessFields, EnvConfig):
    """MetaWorld rendered at `observation_height` x `observation_width` from `camera_name`.

    `task` is one MetaWorld task (`push-v3`; LeRobot's `metaworld-` prefix is accepted). LeRobot 0.7 runs a
    third-party env through its gym integration, one suite of one task per env config, so a comma list or a
    group is refused when the envs are made: run one `lerobot-eval` per task.
    """

    task: str = "push-v3"
    fps: int = 80
    # Steps before truncation; MetaWorld's own limit (max_path_length) is 500.
    episode_length: int = 500
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    camera_name: str = "corner2"
    observation_height: int = 64
    observation_width: int = 64
    # Render without shadows and reflections (4x faster with OSMesa). Must match the dataset's setting.
    fast_render: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=pixels_agent_pos_features_map)

    def __post_init__(self) -> None:
        validate_render_options(self.camera_name, self.observation_height, self.observation_width)
        check_choice("--env.obs_type", self.obs_type, ("pixels", "pixels_agent_pos"))
        check_number("--env.episode_length", self.episode_length, 1, 500, integer=True)
        image_shape = (self.observation_height, self.observation_width, 3)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=image_shape),
        }
        if self.obs_type == "pixels_agent_pos":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(4,))

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "camera_name": self.camera_name,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "max_episode_steps": self.episode_length,
            "fast_render": self.fast_render,
        }

    def render_options(self) -> dict[str, Any]:
        """What this env renders, by the dataset maker's option names (`lerobot_vla_ext.envs.render`)."""
        return {"camera_name": self.camera_name, "image_height": self.observation_height,
                "image_width": self.observation_width, "fast_render": self.fast_render}  # fmt: skip

    def get_env_processors(self):
        """LeRobot's env processor hook: writes `render_options` into each batch's info, where our policies'
        preprocessors compare them with their training data's (`lerobot_vla_ext.envs.render`)."""
        from lerobot.processor import PolicyProcessorPipeline

        from lerobot_vla_ext.envs.render import RenderInfoStep

        preprocessor = PolicyProcessorPipeline(steps=[RenderInfoStep(render=self.render_options())])
        return preprocessor, PolicyProcessorPipeline(steps=[])

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's env API: our gym id for this task, at this resolution and camera, with the wrappers."""
        tasks = resolve_tasks(self.task)
        if len(tasks) != 1:
            raise ConfigError(
                f"`--env.task`={self.task!r} names {len(tasks)} MetaWorld tasks; `--env.type={ENV_TYPE}` runs one "
                "task per lerobot-eval on LeRobot 0.7 (a plugin env is one gym suite): run one lerobot-eval per task."
            )
        from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

        gym_kwargs = {"task": tasks[0], "fps": self.fps, **self.gym_kwargs, "robustness": self.robustness_options()}
        return gym_sim_settings(
            self,
            "metaworld",
            gym_kwargs,
            instruction=TASK_DESCRIPTIONS[tasks[0]],
            state_names=("eef.x", "eef.y", "eef.z", "gripper.opening"),
            action_names=("eef.delta.x", "eef.delta.y", "eef.delta.z", "gripper.command"),
            robot_type="sawyer",
        )
