"""Scripted-expert MetaWorld demonstrations as a LeRobotDataset v3 folder.

The experts are MetaWorld's hand-written policies (`lerobot.sim.integrations.metaworld.TASK_POLICY_MAPPING`), acting on
the simulator's 39-D state; the dataset records what a policy sees in `--env.type=vla_ext_metaworld` at
the same resolution and camera (the rollouts run in that very gym env):

    observation.image  (H, W, 3) uint8, stored as image files
    observation.state  (4,) float32  end-effector xyz + gripper opening
    action             (4,) float32  [dx, dy, dz, gripper] in [-1, 1]
    task               the task's language description, e.g. "Push the puck to a goal"

Each attempt resets the env with its own seed (recorded in meta/vla_ext_maker.json with its outcome).
Only successful episodes are kept unless `keep_failures` is set.

    lerobot-vla-data metaworld --root data/mw --tasks push-v3,reach-v3 --episodes-per-task 10
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_vla_ext.checks import check_number
from lerobot_vla_ext.data.instructions import instruction
from lerobot_vla_ext.data.writer import (
    collect_task_episodes,
    image_feature,
    staged_dataset,
    task_summary,
    vector_feature,
)

STATE_NAMES = ["x", "y", "z", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]


@dataclass
class MetaworldMakerConfig:
    root: Path = field(metadata={"help": "Folder the dataset is written to (must not exist unless --overwrite)."})
    repo_id: str = field(default="local/metaworld", metadata={"help": "repo_id recorded in the dataset."})
    tasks: str = field(
        default="push-v3",
        metadata={"help": "Task, comma list of tasks, or group: MT10, MT50, easy, medium, hard, very_hard."},
    )
    episodes_per_task: int = field(default=10, metadata={"help": "Episodes kept per task."})
    image_height: int = field(default=64, metadata={"help": "Rendered image height in pixels (>= 8)."})
    image_width: int = field(default=64, metadata={"help": "Rendered image width in pixels (>= 8)."})
    camera_name: str = field(
        default="corner2",
        metadata={"help": "MetaWorld camera: corner, corner2, corner3, topview, behindGripper, gripperPOV."},
    )
    fast_render: bool = field(
        default=True,
        metadata={"help": "Render without shadows and reflections (4x faster on CPU); eval with the same setting."},
    )
    max_episode_steps: int = field(default=500, metadata={"help": "Steps per attempt before it counts as failed."})
    seed: int = field(default=0, metadata={"help": "Seed of the generator that draws each attempt's reset seed."})
    keep_failures: bool = field(default=False, metadata={"help": "Also keep episodes the expert did not finish."})
    max_attempts_per_episode: int = field(
        default=3, metadata={"help": "Give up on a task after episodes_per_task x this many attempts."}
    )
    fps: int = field(default=80, metadata={"help": "Frames per second recorded (MetaWorld's control rate is 80)."})
    instructions_per_task: int = field(
        default=1,
        metadata={"help": "Paraphrased instructions per task (data/instructions.py); episode k uses paraphrase k mod "
                  "n. 1: LeRobot's description, what lerobot-eval shows."},
    )  # fmt: skip
    overwrite: bool = field(default=False, metadata={"help": "Replace an existing dataset at --root."})

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        from lerobot_vla_ext.envs.metaworld import resolve_tasks, validate_render_options  # not at --help

        self.task_names = resolve_tasks(self.tasks, "--tasks")
        validate_render_options(
            self.camera_name, self.image_height, self.image_width, ("--camera-name", "--image-height", "--image-width")
        )
        counts = ("episodes_per_task", "max_episode_steps", "max_attempts_per_episode", "fps", "instructions_per_task")
        for name in counts:
            check_number(f"--{name.replace('_', '-')}", getattr(self, name), 1, integer=True)
        for task in self.task_names:  # every task needs that many paraphrases (refused before any rollout)
            instruction(task, 0, self.instructions_per_task)


def _features(cfg: MetaworldMakerConfig) -> dict:
    return {
        "observation.image": image_feature(cfg.image_height, cfg.image_width),
        "observation.state": vector_feature(STATE_NAMES),
        "action": vector_feature(ACTION_NAMES),
    }


def make_metaworld_dataset(cfg: MetaworldMakerConfig):
    """Write the dataset and return it (a `LeRobotDataset` loaded from `cfg.root`).

    Raises RuntimeError, leaving nothing at `cfg.root`, when a task gets fewer than `episodes_per_task`
    successful episodes within its attempt budget.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING

    from lerobot_vla_ext.envs.metaworld_gym import ResizedMetaworldEnv

    # metaworld's scripted experts warn each time they clip a command to [-1, 1], which the env does anyway
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", module="metaworld")
    rng = np.random.default_rng(cfg.seed)
    record: dict = {"maker": "metaworld", "options": asdict(cfg), "episodes": [], "failed_attempts": [], "tasks": {}}
    create = dict(repo_id=cfg.repo_id, fps=cfg.fps, features=_features(cfg), robot_type="sawyer")
    with staged_dataset(cfg.root, cfg.overwrite, record, **create) as dataset:
        progress = tqdm(total=len(cfg.task_names) * cfg.episodes_per_task, desc="metaworld episodes", unit="ep")
        for task in cfg.task_names:
            env = ResizedMetaworldEnv(
                task=task,
                camera_name=cfg.camera_name,
                obs_type="pixels_agent_pos",
                observation_height=cfg.image_height,
                observation_width=cfg.image_width,
                max_episode_steps=cfg.max_episode_steps,
                fast_render=cfg.fast_render,
            )
            expert = TASK_POLICY_MAPPING[task]()

            def attempt(_: int, env=env, expert=expert, task=task) -> tuple[dict, bool]:
                seed = int(rng.integers(0, 2**31 - 1))
                kept = sum(e["task"] == task for e in record["episodes"])
                text, index = instruction(task, kept, cfg.instructions_per_task)
                success, length = _rollout(env, expert, seed, cfg.max_episode_steps, dataset, text)
                entry = {"task": task, "seed": seed, "success": success, "length": length}
                return entry | ({"instruction": index} if cfg.instructions_per_task > 1 else {}), success

            started = time.perf_counter()
            try:
                attempts = collect_task_episodes(
                    dataset, record, attempt, cfg.episodes_per_task,
                    cfg.episodes_per_task * cfg.max_attempts_per_episode, cfg.keep_failures, progress,
                    expert=f"The {task} expert",
                    advice="Raise --max-attempts-per-episode or --max-episode-steps, or pass --keep-failures.",
                )  # fmt: skip
            finally:
                env.close()
            record["tasks"][task] = summary = task_summary(record, "task", task, env.task_description, started)
            logging.info("%s: expert success %d/%d", task, summary["successes"], attempts)
        progress.close()
    return LeRobotDataset(cfg.repo_id, root=cfg.root)


def _rollout(env, expert, seed: int, max_steps: int, dataset, text: str | None = None) -> tuple[bool, int]:
    """Run the expert for one episode, adding every frame to `dataset`'s episode buffer, labelled `text`
    (default: the env's task description)."""
    observation, _ = env.reset(seed=seed)
    for step in range(max_steps):
        action = np.clip(expert.get_action(env.raw_state()), -1.0, 1.0).astype(np.float32)
        dataset.add_frame(
            {
                "observation.image": observation["pixels"],
                "observation.state": observation["agent_pos"].astype(np.float32),
                "action": action,
                "task": text or env.task_description,
            }
        )
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return bool(info["is_success"]), step + 1
    return False, max_steps
