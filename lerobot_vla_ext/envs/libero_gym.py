"""The gym side of ``vla_ext_libero`` with robustness options (imports LIBERO; the config module does not).

LeRobot 0.7 builds LIBERO's sub-envs inside its own integration, with no hook for wrappers, so a run that
perturbs the env goes through LeRobot's `gym` integration instead (`lerobot_vla_ext.envs.common`). The env is
still LeRobot's: `make_gym_env` takes one sub-env from its integration's own factories
(`lerobot.sim.integrations.libero.env_fns`) and wraps it:

    InitialStateFromSeed     the reset seed picks LIBERO's fixed initial state (the gym integration gives every
                             sub-env the same factory, so the sub-env index LeRobot ties to a state is not known)
    NonStationaryObservation the images of both cameras and the 8-D state, on LIBERO's raw observation
    ActionFrameRotation      the env executes R_test^T a on [dx, dy, dz, rotvec, gripper]
    GymCanonicalObservation  LeRobot's LIBERO observation mapping (images rotated 180 degrees, the 8-D state),
                             written in the form the gym integration maps to the same `observation.*` keys
"""

from __future__ import annotations

from typing import Any

from lerobot_vla_ext.checks import require_extra

require_extra("libero", "libero", "`--env.type=vla_ext_libero`")
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from lerobot.sim.integrations import libero as lerobot_libero  # noqa: E402
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE  # noqa: E402

from lerobot_vla_ext.envs.wrappers import ActionFrameRotation, NonStationaryObservation  # noqa: E402
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS  # noqa: E402
from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig  # noqa: E402

# LIBERO's raw state entries LeRobot's mapping builds observation.state from (eef pos, eef axis-angle, gripper)
STATE_KEYS = ("robot_state/eef/pos", "robot_state/eef/quat", "robot_state/gripper/qpos")


class InitialStateFromSeed(gym.Wrapper):
    """Episode with reset seed s starts from LIBERO's fixed initial state `offset + s` (modulo the task's states,
    as LeRobot's env takes them).

    lerobot-eval seeds episode k of a task with `--seed` + k, so with LeRobot's default seed 1000 (a multiple of
    LIBERO's 50 states) episode k starts from state offset + k: LeRobot's own order at offset 0. A reset without
    a seed keeps LeRobot's counter (the next state), shifted by `offset`.
    """

    def __init__(self, env: gym.Env, offset: int):
        super().__init__(env)
        self.offset = offset
        self.env.unwrapped.init_state_id += offset

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.env.unwrapped.init_state_id = self.offset + int(seed)
        return self.env.reset(seed=seed, options=options)


class GymCanonicalObservation(gym.ObservationWrapper):
    """LeRobot's LIBERO mapping (`lerobot.sim.integrations.libero.canonical_observation`), re-keyed as the gym
    integration's mapping reads it: "pixels" (a dict of images) and "agent_pos". The gym mapping then gives the
    same `observation.images.*` / `observation.state` arrays, unflipped (they are flipped here, once)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        # LeRobot describes the env from its space's sample: the space of what `observation` returns
        example = self.observation(env.observation_space.sample())
        images = {name: spaces.Box(0, 255, image.shape, np.uint8) for name, image in example["pixels"].items()}
        described: dict[str, spaces.Space] = {"pixels": spaces.Dict(images)}
        if "agent_pos" in example:
            described["agent_pos"] = spaces.Box(-np.inf, np.inf, example["agent_pos"].shape, np.float32)
        self.observation_space = spaces.Dict(described)

    def observation(self, observation: dict) -> dict:
        mapped = lerobot_libero.canonical_observation(observation)
        pixels = {
            key.removeprefix(f"{OBS_IMAGES}."): value for key, value in mapped.items() if key.startswith(OBS_IMAGES)
        }
        result: dict[str, Any] = {"pixels": pixels}
        if OBS_STATE in mapped:
            result["agent_pos"] = mapped[OBS_STATE]
        return result


def make_gym_env(
    suite: str,
    task_id: int,
    *,
    init_state_offset: int = 0,
    robustness: dict[str, dict[str, Any]] | None = None,
    fps: float | None = None,
    libero_options: dict[str, Any],
) -> gym.Env:
    """LeRobot's LIBERO env of `suite` task `task_id` (`libero_options`: the keyword arguments of its
    integration's `env_fns`, as `LiberoEnvConfig.sim_settings` gives them), with the wrappers above."""
    options = dict(libero_options)
    gym_kwargs = {**options.pop("gym_kwargs", {}), "task_ids": [task_id]}
    (factory,) = lerobot_libero.env_fns(task=suite, n_envs=1, gym_kwargs=gym_kwargs, **options)[suite][task_id]
    env: gym.Env = InitialStateFromSeed(factory(), init_state_offset)
    robustness = robustness or {}
    perturbation = PerturbationConfig(**robustness.get("perturbation", {}))
    rotation = ActionRotationConfig(**robustness.get("action_rotation", {}))
    if perturbation.active:
        agent_pos = gym_kwargs.get("obs_type", "pixels_agent_pos") == "pixels_agent_pos"
        env = NonStationaryObservation(env, perturbation, ("pixels",), STATE_KEYS if agent_pos else (), fps=fps)
    if rotation.active:
        env = ActionFrameRotation(env, rotation, ACTION_LAYOUTS["xyz_rotvec_gripper"])
    return GymCanonicalObservation(env)
