"""A memory-dependent task, registered into LeRobot as ``--env.type=vla_ext_memory_cue``.

A point agent starts at the bottom of a square arena with two identical grey targets at the top left and top
right. For the first `cue_steps` steps a coloured band at the top of the image says which target is the
goal (red: left, blue: right); then it disappears. The scripted expert first drives straight up for
`approach_steps` steps (so neither the image nor the state says anything about the goal by then) and only
then turns to the goal. An episode succeeds when the agent reaches the goal, fails when it touches the other
target or runs out of steps. A policy that sees only the current frame can only guess once the cue is gone
(50 %); one that remembers the first frames can succeed.

    "pixels"    -> observation.image  (H, W, 3) uint8
    "agent_pos" -> observation.state  (4,)  [x, y, 0, 0] (padded so actions and state share MetaWorld's 4-D)
    action                            (4,)  [dx, dy, dz, gripper] in [-1, 1]; dz and gripper are ignored

Keep the policy's `n_action_steps` below `approach_steps`: a chunk planned while the cue is visible would
carry the turn regardless of memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.envs.common import (
    RobustnessFields,
    gym_sim_settings,
    pixels_agent_pos_features_map,
    with_robustness,
)

ENV_TYPE = "vla_ext_memory_cue"
TASK = "reach the target the cue pointed to"
TARGETS = np.array([[-0.6, 0.6], [0.6, 0.6]])  # left, right
START = np.array([0.0, -0.8])
CUE_COLOURS = np.array([[230, 40, 40], [40, 80, 230]], dtype=np.uint8)  # red -> left, blue -> right
STEP_SIZE = 0.12
RADIUS = 0.15


class MemoryCueEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self, image_size: int = 32, cue_steps: int = 3, max_episode_steps: int = 40, obs_type="pixels_agent_pos"
    ):
        super().__init__()
        if image_size < 16:
            raise ValueError(f"`observation_height` / `observation_width` must be >= 16. Got {image_size}.")
        self.image_size, self.cue_steps, self.max_episode_steps, self.obs_type = (
            image_size,
            cue_steps,
            max_episode_steps,
            obs_type,
        )
        self.task, self.task_description = "memory_cue", TASK
        self._max_episode_steps = max_episode_steps  # read by lerobot-eval's rollout
        spaces = {"pixels": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)}
        if obs_type == "pixels_agent_pos":
            spaces["agent_pos"] = gym.spaces.Box(-2, 2, (4,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1, 1, (4,), np.float32)
        self.goal, self.position, self.t = 0, START.copy(), 0

    def reset(self, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self.goal = int(self.np_random.integers(2))
        self.position, self.t = START.copy(), 0
        return self._observation(), {"is_success": False, "goal": self.goal}

    def step(self, action):
        move = np.clip(np.asarray(action, dtype=np.float64)[:2], -1.0, 1.0) * STEP_SIZE
        self.position = np.clip(self.position + move, -1.0, 1.0)
        self.t += 1
        distances = np.linalg.norm(TARGETS - self.position, axis=1)
        success = bool(distances[self.goal] < RADIUS)
        wrong = bool(distances[1 - self.goal] < RADIUS)
        terminated = success or wrong
        truncated = not terminated and self.t >= self.max_episode_steps
        info = {"is_success": success, "goal": self.goal}
        return self._observation(), float(success), terminated, truncated, info

    def _pixel(self, point: np.ndarray) -> tuple[int, int]:
        n = self.image_size
        col = int(round((point[0] + 1) / 2 * (n - 1)))
        row = int(round((1 - (point[1] + 1) / 2) * (n - 1)))
        return row, col

    def render(self) -> np.ndarray:
        n = self.image_size
        image = np.full((n, n, 3), 30, dtype=np.uint8)
        band = max(2, n // 10)
        if self.t < self.cue_steps:
            image[:band] = CUE_COLOURS[self.goal]
        half = max(1, n // 20)
        for target in TARGETS:
            row, col = self._pixel(target)
            image[max(row - half, band) : row + half + 1, col - half : col + half + 1] = 150
        row, col = self._pixel(self.position)
        image[max(row - half, 0) : row + half + 1, max(col - half, 0) : col + half + 1] = 255
        return image

    def _observation(self) -> dict:
        observation = {"pixels": self.render()}
        if self.obs_type == "pixels_agent_pos":
            observation["agent_pos"] = np.array([*self.position, 0.0, 0.0], dtype=np.float32)
        return observation


class MemoryCueExpert:
    """Straight up for `approach_steps`, then to the goal (with small seeded noise after the turn)."""

    def __init__(self, approach_steps: int = 5, noise: float = 0.05, seed: int = 0):
        self.approach_steps, self.noise = approach_steps, noise
        self.rng = np.random.default_rng(seed)

    def action(self, env: MemoryCueEnv) -> np.ndarray:
        if env.t < self.approach_steps:
            return np.array([0.0, 1.0, 0.0, 0.0], dtype=np.float32)
        direction = (TARGETS[env.goal] - env.position) / STEP_SIZE
        direction = np.clip(direction + self.rng.normal(0, self.noise, 2), -1.0, 1.0)
        return np.array([*direction, 0.0, 0.0], dtype=np.float32)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class VlaExtMemoryCueEnvConfig(RobustnessFields, EnvConfig):
    """The cue-memory task (module docstring); `task` is fixed."""

    task: str = "memory_cue"
    fps: int = 10
    episode_length: int = 40
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 32
    observation_width: int = 32
    cue_steps: int = 3
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=pixels_agent_pos_features_map)

    def __post_init__(self) -> None:
        if self.observation_height != self.observation_width:
            raise ConfigError(
                f"`--env.observation_height` and `--env.observation_width` must be equal. Got "
                f"{self.observation_height}, {self.observation_width}."
            )
        check_number("--env.observation_height (pixels)", self.observation_height, 16, integer=True)
        check_choice("--env.obs_type", self.obs_type, ("pixels", "pixels_agent_pos"))
        for name in ("cue_steps", "episode_length", "fps"):
            check_number(f"--env.{name}", getattr(self, name), 1, integer=True)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "pixels": PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            ),
        }
        if self.obs_type == "pixels_agent_pos":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(4,))

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.observation_height, "cue_steps": self.cue_steps,
                "max_episode_steps": self.episode_length, "obs_type": self.obs_type}  # fmt: skip

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's env API: our gym id with this config's options and wrappers (`envs.common`)."""
        gym_kwargs = {**self.gym_kwargs, "fps": self.fps, "robustness": self.robustness_options()}
        return gym_sim_settings(self, "memory_cue", gym_kwargs, instruction=TASK,
                                state_names=("x", "y", "pad.z", "pad.gripper"),
                                action_names=("delta.x", "delta.y", "delta.z", "gripper.command"))  # fmt: skip


def make_gym_env(robustness: dict | None = None, fps: float | None = None, **kwargs: Any) -> gym.Env:
    """The entry point of our gym id: `MemoryCueEnv(**kwargs)` with the robustness wrappers `robustness` asks for."""
    env = MemoryCueEnv(**kwargs)
    return with_robustness(env, robustness, obs_type=env.obs_type, fps=fps)
