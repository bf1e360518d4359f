"""Scripted-expert LIBERO pick-and-place demonstrations (LIBERO-Object) as a LeRobotDataset v3 folder.

The expert reads the simulator's privileged state (the object's and the basket's body positions, the gripper
site) and drives LIBERO's delta end-effector controller (OSC_POSE, 7-D actions in [-1, 1]: 5 cm / step per
unit of translation, rotation kept at zero, gripper -1 open / +1 closed) through six phases:

    approach  above the object (10 cm)          descend  to the object's body centre
    grasp     close the gripper (12 steps)      lift     straight up to 30 cm
    carry     above the basket at 30 cm         lower    to 18 cm above the basket, then release (open)

Each phase ends when the gripper is within 1 cm of its target (2 cm for the lift; horizontal only for the
carry) or after its step budget. The episode is kept when LIBERO's own success check passes.

The rollouts run in LeRobot's `LiberoEnv` (what `lerobot-eval --env.type=libero` steps), and each frame is
recorded as lerobot-eval hands it to a policy: `preprocess_observation` then LeRobot's `LiberoProcessorStep`
(both cameras rotated by 180 degrees, the 8-D state eef pos + axis-angle + gripper qpos), images stored as
uint8 files:

    observation.images.image   (H, W, 3)  agentview camera
    observation.images.image2  (H, W, 3)  wrist camera
    observation.state          (8,)       float32
    action                     (7,)       float32
    task                       the task's language instruction

Initial states: LIBERO ships 50 fixed initial states per task; `lerobot-eval` uses states 0, 1, 2, ... (one
per episode). The maker takes them from the other end (49, 48, ...), so data and evaluation scenes are
disjoint as long as attempts + evaluation episodes <= 50 per task. Resets are soft (no model rebuild).

    lerobot-vla-data libero --root data/libero_object --episodes-per-task 10 --image-size 128
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_vla_ext.data.writer import finish_attempt, image_feature, staged_dataset, task_summary, vector_feature

STATE_NAMES = ["x", "y", "z", "ax", "ay", "az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
CAMERAS = {"agentview_image": "image", "robot0_eye_in_hand_image": "image2"}  # LeRobot's LIBERO mapping
INIT_STATES_PER_TASK = 50


@dataclass(frozen=True)
class Phase:
    name: str
    gripper: float  # -1 open, +1 closed
    budget: int  # steps before the phase ends anyway
    tolerance: float | None  # metres; None: the phase lasts `budget` steps


PHASES = (
    Phase("approach", -1.0, 80, 0.01),
    Phase("descend", -1.0, 50, 0.01),
    Phase("grasp", 1.0, 12, None),
    Phase("lift", 1.0, 60, 0.02),
    Phase("carry", 1.0, 100, 0.01),
    Phase("lower", 1.0, 40, 0.01),
    Phase("release", -1.0, 20, None),
)
APPROACH_HEIGHT, CARRY_HEIGHT, RELEASE_HEIGHT = 0.10, 0.30, 0.18  # metres
MAX_STEP = 0.05  # the OSC controller's translation per step at action 1 (robosuite's output_max)


class PickPlaceExpert:
    """Picks `obj` and places it above `target` (body names of a LIBERO env) with delta eef actions."""

    def __init__(self, libero_env, obj: str, target: str):
        self.env, self.obj, self.target = libero_env, obj, target
        self.robot = libero_env.robots[0]
        self.phase, self.steps_in_phase, self.hold = 0, 0, None

    def _body(self, name: str) -> np.ndarray:
        return self.env.sim.data.body_xpos[self.env.obj_body_id[name]].copy()

    def _gripper(self) -> np.ndarray:
        return self.env.sim.data.site_xpos[self.robot.eef_site_id].copy()

    @property
    def done(self) -> bool:
        return self.phase >= len(PHASES)

    def _goal(self, phase: Phase) -> np.ndarray:
        obj, target = self._body(self.obj), self._body(self.target)
        if phase.name == "approach":
            return obj + [0.0, 0.0, APPROACH_HEIGHT]
        if phase.name == "descend":
            return obj
        if phase.name == "lift":
            return np.array([self.hold[0], self.hold[1], CARRY_HEIGHT])
        if phase.name == "carry":
            return np.array([target[0], target[1], CARRY_HEIGHT])
        if phase.name == "lower":
            return target + [0.0, 0.0, RELEASE_HEIGHT]
        return self.hold  # grasp, release: stay where the gripper was when the phase began

    def action(self) -> np.ndarray:
        """The next 7-D action; advances the phase when its target is reached or its budget is spent."""
        if self.done:
            return np.array([0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32)
        phase, gripper = PHASES[self.phase], self._gripper()
        error = self._goal(phase) - gripper
        action = np.zeros(7, dtype=np.float32)
        action[:3] = np.clip(error / MAX_STEP, -1.0, 1.0)
        action[6] = phase.gripper
        self.steps_in_phase += 1
        distance = np.linalg.norm(error[:2] if phase.name == "carry" else error)
        if self.steps_in_phase >= phase.budget or (phase.tolerance is not None and distance < phase.tolerance):
            self.phase, self.steps_in_phase = self.phase + 1, 0
            if not self.done and PHASES[self.phase].tolerance is None:  # grasp, release: hold this position
                self.hold = gripper
        return action


@dataclass
class LiberoMakerConfig:
    root: Path = field(metadata={"help": "Folder the dataset is written to (must not exist unless --overwrite)."})
    repo_id: str = field(default="local/libero_object", metadata={"help": "repo_id recorded in the dataset."})
    suite: str = field(default="libero_object", metadata={"help": "LIBERO suite (the expert handles libero_object)."})
    task_ids: str = field(default="all", metadata={"help": "Comma list of task ids of the suite, or 'all'."})
    episodes_per_task: int = field(default=10, metadata={"help": "Successful episodes kept per task."})
    image_size: int = field(default=128, metadata={"help": "Square camera resolution in pixels (>= 32)."})
    max_episode_steps: int = field(default=400, metadata={"help": "Steps per attempt before it counts as failed."})
    max_attempts_per_episode: int = field(
        default=2, metadata={"help": "Give up on a task after episodes_per_task x this many attempts."}
    )
    keep_failures: bool = field(default=False, metadata={"help": "Also keep episodes the expert did not finish."})
    overwrite: bool = field(default=False, metadata={"help": "Replace an existing dataset at --root."})

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if self.suite != "libero_object":
            raise ValueError(f"`suite` must be 'libero_object' (the expert's tasks). Got {self.suite!r}.")
        for name in ("episodes_per_task", "max_episode_steps", "max_attempts_per_episode"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1. Got {getattr(self, name)}.")
        if self.image_size < 32:
            raise ValueError(f"`image_size` must be >= 32. Got {self.image_size}.")
        if self.episodes_per_task * self.max_attempts_per_episode > INIT_STATES_PER_TASK:
            raise ValueError(
                f"`episodes_per_task` x `max_attempts_per_episode` = "
                f"{self.episodes_per_task * self.max_attempts_per_episode} exceeds LIBERO's "
                f"{INIT_STATES_PER_TASK} initial states per task."
            )
        if self.task_ids != "all":
            ids = [int(i) for i in self.task_ids.split(",") if i.strip()]
            if not ids or any(not 0 <= i < 10 for i in ids):
                raise ValueError(f"`task_ids` must be 'all' or ids in 0..9. Got {self.task_ids!r}.")

    @property
    def ids(self) -> list[int]:
        return list(range(10)) if self.task_ids == "all" else [int(i) for i in self.task_ids.split(",")]


def _features(size: int) -> dict:
    features = {f"observation.images.{name}": image_feature(size, size) for name in CAMERAS.values()}
    features["observation.state"] = vector_feature(STATE_NAMES)
    features["action"] = vector_feature(ACTION_NAMES)
    return features


def make_env(suite_name: str, task_id: int, image_size: int, max_steps: int):
    """LeRobot's LiberoEnv of one task, both cameras at `image_size`, soft resets from the fixed init states."""
    from lerobot.envs.libero import LiberoEnv, _get_suite

    return LiberoEnv(
        task_suite=_get_suite(suite_name),
        task_id=task_id,
        task_suite_name=suite_name,
        episode_length=max_steps,
        camera_name=",".join(CAMERAS),
        obs_type="pixels_agent_pos",
        observation_width=image_size,
        observation_height=image_size,
        init_states=True,
        camera_name_mapping=CAMERAS,
        hard_reset=False,
    )


class FrameRecorder:
    """An env observation as lerobot-eval gives it to a policy (LeRobot's own functions), as dataset values."""

    def __init__(self):
        from lerobot.processor.env_processor import LiberoProcessorStep

        self.step = LiberoProcessorStep()

    def __call__(self, observation: dict) -> dict[str, np.ndarray]:
        from lerobot.envs.utils import preprocess_observation

        batched = _add_batch_dim(observation)
        processed = self.step.observation(preprocess_observation(batched))
        frame = {}
        for name in CAMERAS.values():
            image = processed[f"observation.images.{name}"][0]  # (3, H, W) float in [0, 1]
            frame[f"observation.images.{name}"] = (image.permute(1, 2, 0) * 255).round().byte().numpy()
        frame["observation.state"] = processed["observation.state"][0].numpy().astype(np.float32)
        return frame


def _add_batch_dim(value):
    if isinstance(value, dict):
        return {key: _add_batch_dim(item) for key, item in value.items()}
    return np.asarray(value)[None]


def make_libero_dataset(cfg: LiberoMakerConfig):
    """Write the dataset and return it (a `LeRobotDataset` at `cfg.root`); per-task expert success in its
    maker record. Raises RuntimeError (nothing written) when a task keeps fewer than `episodes_per_task`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    record: dict = {"maker": "libero", "options": asdict(cfg), "episodes": [], "failed_attempts": [], "tasks": {}}
    recorder = FrameRecorder()
    create = dict(repo_id=cfg.repo_id, fps=20, features=_features(cfg.image_size), robot_type="panda")
    with staged_dataset(cfg.root, cfg.overwrite, record, **create) as dataset:
        progress = tqdm(total=len(cfg.ids) * cfg.episodes_per_task, desc="libero episodes", unit="ep")
        for task_id in cfg.ids:
            env = make_env(cfg.suite, task_id, cfg.image_size, cfg.max_episode_steps)
            kept, attempts, started = 0, 0, time.perf_counter()
            while kept < cfg.episodes_per_task:
                if attempts >= cfg.episodes_per_task * cfg.max_attempts_per_episode:
                    env.close()
                    raise RuntimeError(
                        f"The LIBERO expert succeeded in {kept} of {attempts} attempts on {cfg.suite} task "
                        f"{task_id} ({env.task_description!r}); {cfg.episodes_per_task} episodes were asked. "
                        "Raise --max-attempts-per-episode, or pass --keep-failures."
                    )
                init_state = INIT_STATES_PER_TASK - 1 - attempts  # disjoint from lerobot-eval's 0, 1, 2, ...
                attempts += 1
                success, length = rollout(env, init_state, cfg.max_episode_steps, recorder, dataset)
                entry = {"task_id": task_id, "init_state": init_state, "success": success, "length": length}
                if finish_attempt(dataset, record, entry, keep=success or cfg.keep_failures):
                    kept += 1
                    progress.update(1)
            summary = task_summary(record, "task_id", task_id, env.task_description, started)
            record["tasks"][str(task_id)] = summary
            logging.info("libero_object task %d: expert success %d/%d", task_id, summary["successes"], attempts)
            env.close()
        progress.close()
    return LeRobotDataset(cfg.repo_id, root=cfg.root)


def rollout(env, init_state: int, max_steps: int, recorder=None, dataset=None) -> tuple[bool, int]:
    """One expert episode from LIBERO initial state `init_state`; frames go to `dataset` when given."""
    env.init_state_id = init_state
    observation, _ = env.reset(seed=init_state)
    libero_env = env._env.env  # noqa: SLF001  (LIBERO's BDDL env: the privileged state the expert reads)
    obj, target = libero_env.obj_of_interest
    expert = PickPlaceExpert(libero_env, obj, target)
    for step in range(max_steps):
        action = expert.action()
        if dataset is not None:
            dataset.add_frame({**recorder(observation), "action": action, "task": env.task_description})
        observation, _, terminated, truncated, info = env.step(action)
        if info["is_success"]:
            return True, step + 1
        if terminated or truncated or expert.done:
            return False, step + 1
    return False, max_steps
