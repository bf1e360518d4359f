"""What our env configs share on LeRobot 0.7's env API: the robustness flags, and running as a gym sim.

LeRobot 0.7 builds every env from its config's `sim_settings()` (`lerobot.envs.make_env`): the settings name
one of LeRobot's simulator integrations (`lerobot.sim.integrations.<type>`), which a plugin cannot add to.
Third-party envs run through its `gym` integration: `gym.make(gym_id, **gym_kwargs)`, the module named
before the id's slash imported first so that it registers the id. Our ids are `lerobot_policy_vla_ext/<name>-v0`:
the plugin module, whose import (here, in an async env worker, or LeRobot's own plugin discovery) imports this
package, which registers them (`register_gym_envs`). Their entry points build the env and wrap it
with the active robustness wrappers, so the wrappers see the raw observations ("pixels", "agent_pos") and
every reset's seed, before LeRobot maps them to `observation.*` keys (`canonical_observation`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS
from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig

# LeRobot's gym integration imports the module named before the slash when an id is not registered yet: the
# plugin module, which registers the ids through this package (a gym namespace cannot hold a dot).
GYM_NAMESPACE = "lerobot_policy_vla_ext"
# env name -> gym entry point ("module:function"); gym ids are f"{GYM_NAMESPACE}/{name}-v0"
GYM_ENTRY_POINTS = {
    "metaworld": "lerobot_vla_ext.envs.metaworld:make_gym_env",
    "memory_cue": "lerobot_vla_ext.envs.memory_cue:make_gym_env",
    "libero": "lerobot_vla_ext.envs.libero_gym:make_gym_env",  # with robustness options (envs/libero.py)
}


def gym_id(name: str) -> str:
    return f"{GYM_NAMESPACE}/{name}-v0"


def register_gym_envs() -> None:
    """Register our gym ids (entry points are strings: nothing is imported until an env is made)."""
    for name, entry_point in GYM_ENTRY_POINTS.items():
        if gym_id(name) not in gym.registry:
            gym.register(id=gym_id(name), entry_point=entry_point, disable_env_checker=True)


@dataclass
class RobustnessFields:
    """`--env.perturbation.*` (non-stationary observation signal) and `--env.action_rotation.*` (the env
    executes R_test^T a); both off by default. Mixed into an `EnvConfig` before it in the bases."""

    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    action_rotation: ActionRotationConfig = field(default_factory=ActionRotationConfig)

    def robustness_options(self) -> dict[str, dict[str, Any]]:
        """The two configs as plain dicts (sim settings travel as YAML-like values, e.g. to an env server)."""
        return {
            "perturbation": dataclasses.asdict(self.perturbation),
            "action_rotation": dataclasses.asdict(self.action_rotation),
        }


def pixels_agent_pos_features_map() -> dict[str, str]:
    """LeRobot keys of a "pixels" + "agent_pos" env's observations (as LeRobot's own MetaWorld env maps them)."""
    return {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}


def gym_sim_settings(
    config,
    name: str,
    gym_kwargs: dict[str, Any],
    *,
    instruction: str,
    state_names: Sequence[str],
    action_names: Sequence[str],
    robot_type: str = "",
) -> dict[str, Any]:
    """LeRobot sim settings that run our gym env `name` (see the module docstring).

    `instruction` becomes the env's `task_description`, the prompt a language-conditioned policy receives (a
    gym.make'd env is wrapped, and gymnasium wrappers do not forward the inner env's attributes).
    """
    kwargs = {"gym_id": gym_id(name), "gym_kwargs": gym_kwargs, "disable_env_checker": True,
              "instruction": instruction}  # fmt: skip
    return {
        "type": "gym",
        "task": config.task,
        "fps": config.fps,
        "control_mode": "delta",
        "state_names": tuple(state_names) if config.obs_type == "pixels_agent_pos" else (),
        "action_names": tuple(action_names),
        "robot_type": robot_type,
        "kwargs": kwargs,
    }


def with_robustness(
    env: gym.Env,
    robustness: dict[str, dict[str, Any]] | None,
    *,
    obs_type: str,
    fps: float | None,
) -> gym.Env:
    """A "pixels" (+ "agent_pos") env with 4-D xyz + gripper actions, wrapped with the active robustness wrappers
    of `robustness` (`RobustnessFields.robustness_options`)."""
    from lerobot_vla_ext.envs.wrappers import ActionFrameRotation, NonStationaryObservation

    robustness = robustness or {}
    perturbation = PerturbationConfig(**robustness.get("perturbation", {}))
    rotation = ActionRotationConfig(**robustness.get("action_rotation", {}))
    if perturbation.active:
        state_keys = ("agent_pos",) if obs_type == "pixels_agent_pos" else ()
        env = NonStationaryObservation(env, perturbation, ("pixels",), state_keys, fps=fps)
    if rotation.active:
        env = ActionFrameRotation(env, rotation, ACTION_LAYOUTS["xyz_gripper"])
    return env
