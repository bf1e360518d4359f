"""The gym side of ``vla_ext_metaworld`` (imports MetaWorld and MuJoCo; the config module does not)."""

from __future__ import annotations

from lerobot_vla_ext.checks import require_extra

require_extra("metaworld", "metaworld", "The vla_ext_metaworld env")
import metaworld  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.sim.integrations.metaworld import MetaworldEnv  # noqa: E402


class ResizedMetaworldEnv(MetaworldEnv):
    """LeRobot's MetaWorld gym env, rendering at ``observation_height`` x ``observation_width``.

    LeRobot's class declares those sizes in its observation space but builds the MuJoCo renderer at 480x480;
    only the construction of the underlying env changes here. Everything else (corner2 flip, success ->
    terminated, seeded object positions, task_description) is LeRobot's.
    """

    def __init__(
        self, task: str, max_episode_steps: int = 500, fast_render: bool = True, benchmark_seed: int = 42, **kwargs
    ):
        super().__init__(task=task, **kwargs)
        self._max_episode_steps = max_episode_steps
        self._fast_render = fast_render
        self._benchmark_seed = benchmark_seed

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        benchmark = metaworld.MT1(self._env_name, seed=self._benchmark_seed)
        env = benchmark.train_classes[self._env_name](
            render_mode="rgb_array",
            camera_name=self.camera_name,
            width=self.observation_width,
            height=self.observation_height,
        )
        env.set_task(benchmark.train_tasks[0])
        if self.camera_name == "corner2":
            env.model.cam_pos[2] = [0.75, 0.075, 0.7]  # LeRobot's corner2 placement, so views match its datasets
        env.reset()
        env._freeze_rand_vec = False  # new object positions at every reset ...
        env.seeded_rand_vec = True  # ... drawn from the seed given to reset(seed=...)
        if self._fast_render:
            # Shadows and reflections are most of OSMesa's software rendering time (64x64 on this CPU:
            # 75 ms -> 19 ms per frame). gymnasium exposes the scene only through its viewer.
            scene = env.mujoco_renderer._get_viewer(self.render_mode).scn
            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._env = env

    def step(self, action: np.ndarray):
        observation, reward, terminated, truncated, info = super().step(action)
        # MetaWorld truncates at its own 500 steps; honour a shorter configured limit as well.
        truncated = bool(truncated) or self._env.curr_path_length >= self._max_episode_steps
        return observation, reward, terminated, truncated, info

    def raw_state(self) -> np.ndarray:
        """The simulator's 39-D state vector, which MetaWorld's scripted experts act on."""
        self._ensure_env()
        return self._env._get_obs()
