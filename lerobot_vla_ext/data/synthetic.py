"""A synthetic LeRobotDataset v3 folder for tests: seconds to make, real structure to learn from.

An end effector moves from a random start toward a task-specific goal while its orientation turns at an
episode-specific angular velocity and the gripper closes half way through. What is recorded:

    observation.images.<camera>  (H, W, 3) uint8: a square at the projected position, task-coloured
    observation.state            (state_dim,) float32: [xyz, orientation rotvec(3), gripper, sin/cos of t ...]
    action                       (A,) float32 laid out by `action_layout`:
        xyz_gripper         [dx, dy, dz, gripper]                          (MetaWorld, A = 4)
        xyz_rotvec_gripper  [dx, dy, dz, rx, ry, rz, gripper]              (LIBERO, A = 7)
        xyz_rpy_gripper     [dx, dy, dz, droll, dpitch, dyaw, gripper]     (CogACT/MVP, A = 7)
    task                         one of `tasks` (episode i gets task i mod len(tasks))

Rotation components are real: the rotvec action w_t is the world-frame rotation with
R_{t+1} = exp([w_t]x) R_t; the rpy action is the extrinsic xyz Euler angles of that same delta rotation.
The state's orientation is R_t as a rotation vector. Gripper: -1 open, +1 closed.

    lerobot-vla-data synthetic --root data/syn --num-episodes 6 --action-layout xyz_rotvec_gripper
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_vla_ext.checks import check_number
from lerobot_vla_ext.data.writer import image_feature, staged_dataset, vector_feature
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS

# Feature names per layout of `lerobot_vla_ext.transforms.ACTION_LAYOUTS` (which says where each part sits).
ACTION_FEATURE_NAMES: dict[str, list[str]] = {
    "xyz_gripper": ["dx", "dy", "dz", "gripper"],
    "xyz_rotvec_gripper": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"],
    "xyz_rpy_gripper": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
}
DEFAULT_TASKS = ("reach the red goal", "reach the green goal", "reach the blue goal")
# Camera c looks along a different axis pair, so cameras show different views of the same motion.
_CAMERA_AXES = ((0, 1), (0, 2), (1, 2))


@dataclass
class SyntheticMakerConfig:
    root: Path = field(metadata={"help": "Folder the dataset is written to (must not exist unless --overwrite)."})
    repo_id: str = field(default="local/synthetic", metadata={"help": "repo_id recorded in the dataset."})
    num_episodes: int = field(default=4, metadata={"help": "Number of episodes."})
    min_length: int = field(default=10, metadata={"help": "Shortest episode, in frames."})
    max_length: int = field(
        default=20, metadata={"help": "Longest episode, in frames (lengths are uniform in between)."}
    )
    cameras: tuple[str, ...] = field(default=("front",), metadata={"help": "Camera names (observation.images.<name>)."})
    image_height: int = field(default=32, metadata={"help": "Image height in pixels (>= 8)."})
    image_width: int = field(default=32, metadata={"help": "Image width in pixels (>= 8)."})
    state_dim: int = field(
        default=8, metadata={"help": "observation.state size (>= 1; first 7 are xyz, rotvec, gripper)."}
    )
    action_layout: str = field(
        default="xyz_rotvec_gripper", metadata={"help": f"Action layout: one of {sorted(ACTION_LAYOUTS)}."}
    )
    tasks: tuple[str, ...] = field(default=DEFAULT_TASKS, metadata={"help": "Language tasks (quote each one)."})
    fps: int = field(default=10, metadata={"help": "Frames per second recorded."})
    seed: int = field(default=0, metadata={"help": "Random seed; the same seed gives the same dataset."})
    overwrite: bool = field(default=False, metadata={"help": "Replace an existing dataset at --root."})

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        for name in ("num_episodes", "min_length", "state_dim", "fps"):
            check_number(f"--{name.replace('_', '-')}", getattr(self, name), 1, integer=True)
        if self.max_length < self.min_length:
            raise ValueError(f"`max_length` must be >= `min_length` ({self.min_length}). Got {self.max_length}.")
        for name in ("image_height", "image_width"):
            if getattr(self, name) < 8:
                raise ValueError(f"`--{name.replace('_', '-')}` must be >= 8 pixels. Got {getattr(self, name)}.")
        if self.action_layout not in ACTION_LAYOUTS:
            raise ValueError(f"`action_layout` must be one of {sorted(ACTION_LAYOUTS)}. Got {self.action_layout!r}.")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"`cameras` must be one or more distinct names. Got {self.cameras}.")
        if not self.tasks or any(not t.strip() for t in self.tasks):
            raise ValueError(f"`tasks` must be one or more non-empty strings. Got {self.tasks}.")


def synthetic_features(cfg: SyntheticMakerConfig) -> dict:
    state_names = ["x", "y", "z", "rx", "ry", "rz", "gripper"]
    state_names += [f"clock_{i}" for i in range(max(0, cfg.state_dim - len(state_names)))]
    features = {f"observation.images.{cam}": image_feature(cfg.image_height, cfg.image_width) for cam in cfg.cameras}
    features["observation.state"] = vector_feature(state_names[: cfg.state_dim])
    features["action"] = vector_feature(ACTION_FEATURE_NAMES[cfg.action_layout])
    return features


def synthetic_episode(cfg: SyntheticMakerConfig, task_index: int, length: int, rng: np.random.Generator) -> list[dict]:
    """Frames of one episode: dicts of numpy arrays keyed like `synthetic_features(cfg)`, plus 'task'."""
    goal = np.eye(3)[task_index % 3] * 0.6 - 0.3  # task-specific goal position
    position = rng.uniform(-0.5, 0.5, size=3)
    orientation = Rotation.from_rotvec(rng.normal(0, 0.5, size=3))
    angular_velocity = rng.normal(0, 0.15, size=3)  # rad per step, world frame
    colour = np.roll([255, 60, 60], task_index % 3)  # red, green, blue by task
    frames = []
    for t in range(length):
        gripper = 1.0 if t >= length // 2 else -1.0
        translation = np.clip(0.3 * (goal - position) + rng.normal(0, 0.01, 3), -0.2, 0.2)
        delta = Rotation.from_rotvec(angular_velocity + rng.normal(0, 0.01, 3))
        if cfg.action_layout == "xyz_rotvec_gripper":
            rotation_part = delta.as_rotvec()
        elif cfg.action_layout == "xyz_rpy_gripper":
            rotation_part = delta.as_euler("xyz")
        else:
            rotation_part = []
        action = np.concatenate([translation, rotation_part, [gripper]]).astype(np.float32)
        phase = 2 * np.pi * t / length
        clock = [(np.sin if i % 2 == 0 else np.cos)(phase * (i // 2 + 1)) for i in range(max(0, cfg.state_dim - 7))]
        state = np.concatenate([position, orientation.as_rotvec(), [gripper], clock])[: cfg.state_dim]
        frame = {"observation.state": state.astype(np.float32), "action": action, "task": cfg.tasks[task_index]}
        for cam_index, cam in enumerate(cfg.cameras):
            frame[f"observation.images.{cam}"] = _render(position, colour, cfg, _CAMERA_AXES[cam_index % 3])
        frames.append(frame)
        position = position + translation
        if cfg.action_layout != "xyz_gripper":
            orientation = delta * orientation  # R_{t+1} = exp(w_t) R_t
    return frames


def _render(position: np.ndarray, colour: np.ndarray, cfg: SyntheticMakerConfig, axes: tuple[int, int]) -> np.ndarray:
    h, w = cfg.image_height, cfg.image_width
    image = np.full((h, w, 3), 30, dtype=np.uint8)
    row = int(np.clip((position[axes[0]] + 1) / 2 * (h - 1), 0, h - 1))
    col = int(np.clip((position[axes[1]] + 1) / 2 * (w - 1), 0, w - 1))
    half = max(1, min(h, w) // 10)
    image[max(0, row - half) : row + half + 1, max(0, col - half) : col + half + 1] = colour
    return image


def make_synthetic_dataset(cfg: SyntheticMakerConfig):
    """Write the dataset and return it (a `LeRobotDataset` loaded from `cfg.root`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(cfg.seed)
    record: dict = {"maker": "synthetic", "options": asdict(cfg), "episodes": []}
    features = synthetic_features(cfg)
    with staged_dataset(
        cfg.root, cfg.overwrite, record, repo_id=cfg.repo_id, fps=cfg.fps, features=features
    ) as dataset:
        for episode_index in range(cfg.num_episodes):
            length = int(rng.integers(cfg.min_length, cfg.max_length + 1))
            task_index = episode_index % len(cfg.tasks)
            for frame in synthetic_episode(cfg, task_index, length, rng):
                dataset.add_frame(frame)
            dataset.save_episode()
            record["episodes"].append({"episode_index": episode_index, "task": cfg.tasks[task_index], "length": length})
    return LeRobotDataset(cfg.repo_id, root=cfg.root)
