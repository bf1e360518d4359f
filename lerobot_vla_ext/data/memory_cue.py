"""Scripted-expert demonstrations of the cue-memory task (`--env.type=vla_ext_memory_cue`).

Each episode resets the env with its own seed (goal left or right at random) and records the expert
(straight up for `approach_steps`, then to the cued target) frame by frame, in the env's feature keys:

    observation.image (H, W, 3) uint8, observation.state (4,), action (4,) [dx, dy, dz, gripper], task

    lerobot-vla-data memory_cue --root data/cue --episodes 60 --image-size 32
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_vla_ext.checks import check_number
from lerobot_vla_ext.data.writer import image_feature, staged_dataset, vector_feature


@dataclass
class MemoryCueMakerConfig:
    root: Path = field(metadata={"help": "Folder the dataset is written to (must not exist unless --overwrite)."})
    repo_id: str = field(default="local/memory_cue", metadata={"help": "repo_id recorded in the dataset."})
    episodes: int = field(default=60, metadata={"help": "Episodes (goal drawn at random per episode)."})
    image_size: int = field(default=32, metadata={"help": "Square image size in pixels (>= 16)."})
    cue_steps: int = field(default=3, metadata={"help": "Steps the cue is visible at an episode's start."})
    approach_steps: int = field(default=5, metadata={"help": "Expert steps straight up before it turns."})
    max_episode_steps: int = field(default=40, metadata={"help": "Steps before an attempt counts as failed."})
    seed: int = field(default=0, metadata={"help": "Seed of the episodes' reset seeds and the expert's noise."})
    overwrite: bool = field(default=False, metadata={"help": "Replace an existing dataset at --root."})

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        for name in ("episodes", "cue_steps", "approach_steps", "max_episode_steps"):
            check_number(f"--{name.replace('_', '-')}", getattr(self, name), 1, integer=True)
        if self.approach_steps < self.cue_steps:
            raise ValueError(
                f"`approach_steps` ({self.approach_steps}) must be >= `cue_steps` ({self.cue_steps}): the expert "
                "must turn only after the cue has gone, or the task needs no memory."
            )


def make_memory_cue_dataset(cfg: MemoryCueMakerConfig):
    """Write the dataset and return it (a `LeRobotDataset` at `cfg.root`); raises if the expert ever fails."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(cfg.seed)
    from lerobot_vla_ext.envs.memory_cue import MemoryCueEnv, MemoryCueExpert

    env = MemoryCueEnv(image_size=cfg.image_size, cue_steps=cfg.cue_steps, max_episode_steps=cfg.max_episode_steps)
    expert = MemoryCueExpert(cfg.approach_steps, seed=cfg.seed)
    features = {
        "observation.image": image_feature(cfg.image_size, cfg.image_size),
        "observation.state": vector_feature(["x", "y", "pad_z", "pad_gripper"]),
        "action": vector_feature(["dx", "dy", "dz", "gripper"]),
    }
    record: dict = {"maker": "memory_cue", "options": asdict(cfg), "episodes": []}
    with staged_dataset(cfg.root, cfg.overwrite, record, repo_id=cfg.repo_id, fps=10, features=features,
                        robot_type="point") as dataset:  # fmt: skip
        for _ in tqdm(range(cfg.episodes), desc="memory_cue episodes", unit="ep"):
            seed = int(rng.integers(0, 2**31 - 1))
            observation, info = env.reset(seed=seed)
            for _ in range(cfg.max_episode_steps):
                action = expert.action(env)
                dataset.add_frame({"observation.image": observation["pixels"],
                                   "observation.state": observation["agent_pos"], "action": action,
                                   "task": env.task_description})  # fmt: skip
                observation, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            if not info["is_success"]:
                raise RuntimeError(f"The memory_cue expert failed (seed {seed}); check the task options.")
            dataset.save_episode()
            record["episodes"].append({"seed": seed, "goal": info["goal"], "length": env.t})
    return LeRobotDataset(cfg.repo_id, root=cfg.root)
