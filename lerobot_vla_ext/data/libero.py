"""Scripted-expert LIBERO pick-and-place demonstrations (LIBERO-Object, -Spatial, -Goal) as a LeRobotDataset v3.

The expert reads the simulator's privileged state (the object's body position, the target's body or region
site position, the gripper site; which object goes where comes from the task's BDDL goal) and drives LIBERO's
delta end-effector controller (OSC_POSE, 7-D actions in [-1, 1]: 5 cm / step per unit of translation, rotation
kept at zero, gripper -1 open / +1 closed) through these phases:

    approach  above the object (10 cm)          descend  to the object's body centre (a bowl: its rim)
    grasp     close the gripper (12 steps)      lift     straight up to 30 cm above the surface
    carry     above the target at 30 cm         lower    to 18 cm above a basket (3 cm: an "on" goal's
                                                         target, e.g. a plate), then release (open)

Each phase ends when the gripper is within 1 cm of its target (2 cm for the lift; horizontal only for the
carry) or after its step budget. The episode is kept when LIBERO's own success check passes.

The rollouts run in LeRobot's `LiberoEnv` (what `lerobot-eval --env.type=libero` steps), and each frame is
recorded as lerobot-eval hands it to a policy: the LIBERO integration's `canonical_observation` (both cameras
rotated by 180 degrees, the 8-D state eef pos + axis-angle + gripper qpos) then `prepare_canonical_observation`,
images stored as uint8 files:

    observation.images.image   (H, W, 3)  agentview camera
    observation.images.image2  (H, W, 3)  wrist camera
    observation.state          (8,)       float32
    action                     (7,)       float32
    task                       the task's language instruction

Initial states: LIBERO ships 50 fixed initial states per task; `lerobot-eval` uses states 0, 1, 2, ... (one
per episode). By default (`--init_states fixed`) the maker takes them from the other end (49, 48, ...), so data
and evaluation scenes are disjoint as long as attempts + evaluation episodes <= 50 per task
(`--env.init_state_offset` evaluates on the data's own states instead, e.g. 40 for states 40-49); resets are
soft (no model rebuild). `--init_states sampled` draws a new scene per attempt instead, with LIBERO's own
placement sampler over the task's BDDL regions (its scenes spread as the fixed states do:
benchmarks/results/libero_scenes.md), seeded by the attempt number: the data is then not capped at 50 episodes
per task and all 50 fixed states stay held out for evaluation. Each of its resets rebuilds the model
(LeRobot's LiberoEnv samples only on hard resets).

    lerobot-vla-data libero --root data/libero_object --episodes-per-task 10 --image-size 128
    lerobot-vla-data libero --suite libero_spatial --root data/libero_spatial --task-ids 0,1,2,3,5,7,8,9
    lerobot-vla-data libero --suite libero_goal --root data/libero_goal --task-ids 1,4,6,8
    lerobot-vla-data libero --root data/libero_object_80 --task-ids 0 --episodes-per-task 80 --init-states sampled
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_vla_ext.checks import check_number
from lerobot_vla_ext.data.writer import (
    collect_task_episodes,
    image_feature,
    staged_dataset,
    task_summary,
    vector_feature,
)

STATE_NAMES = ["x", "y", "z", "ax", "ay", "az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
CAMERAS = {"agentview_image": "image", "robot0_eye_in_hand_image": "image2"}  # LeRobot's LIBERO mapping
# Suites with pick-and-place tasks the expert handles (docs/results/libero_expert.md): LIBERO-Object (objects
# into the basket), LIBERO-Spatial (a black bowl onto the plate, grasped at its rim) and LIBERO-Goal's
# pick-and-place tasks (1, 4, 6, 8: targets that are regions, e.g. the stove's cook region; pass --task-ids,
# its other tasks are refused with their goal named or, when they need a drawer opened first, fail).
EXPERT_SUITES = ("libero_object", "libero_spatial", "libero_goal")
INIT_STATE_MODES = ("fixed", "sampled")  # LIBERO's shipped states 49, 48, ...; or new placements per attempt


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
ON_CLEARANCE = 0.03  # "on" goals: the object's body is released this far above the target's body
MAX_STEP = 0.05  # the OSC controller's translation per step at action 1 (robosuite's output_max)
GRIPPER_SPAN = 0.07  # the Panda's open finger gap is ~7.7 cm: wider objects are grasped at their rim


class PickPlaceExpert:
    """Picks `obj` and places it in / on `target` with delta eef actions. `obj` is a body of the LIBERO env,
    `target` a body or a region (a site such as LIBERO-Goal's "flat_stove_1_cook_region").

    Objects narrower than the open gripper along the fingers' closing axis are grasped at their body centre;
    wider ones (bowls) at the collision geom farthest along that axis, the rim, and carried with that offset
    so the object's centre ends over the target. `relation` is the BDDL goal's predicate: "in" releases
    RELEASE_HEIGHT above the target (a basket), "on" lowers the object to ON_CLEARANCE above it first.
    """

    def __init__(self, libero_env, obj: str, target: str, relation: str = "in"):
        if relation not in ("in", "on"):
            raise ValueError(f"`relation` must be 'in' or 'on' (a BDDL goal predicate). Got {relation!r}.")
        self.env, self.obj, self.target, self.relation = libero_env, obj, target, relation
        self.robot = libero_env.robots[0]
        self.phase, self.steps_in_phase, self.hold = 0, 0, None
        self.offset = self._grasp_point() - self._position(obj)
        # heights are measured from the supporting surface: LIBERO-Object's floor scenes sit near z = 0, the
        # table scenes of the other suites near z = 0.9; the lower of object and target stands in for it
        self.surface = min(self._position(obj)[2], self._position(target)[2])

    def _closing_axis(self) -> np.ndarray:
        model, data = self.env.sim.model, self.env.sim.data
        left, right = (data.body_xpos[model.body_name2id(f"gripper0_{side}finger")] for side in ("left", "right"))
        return (left - right) / np.linalg.norm(left - right)

    def _grasp_point(self) -> np.ndarray:
        """The body centre, or for objects wider than the gripper the rim geom farthest along the closing axis."""
        model, data = self.env.sim.model, self.env.sim.data
        body, axis = self.env.obj_body_id[self.obj], self._closing_axis()
        in_object = [
            g for g in range(model.ngeom) if model.geom_contype[g] and _root_body(model, model.geom_bodyid[g], body)
        ]
        centres = np.array([data.geom_xpos[g] for g in in_object])
        reach = np.array([abs(data.geom_xmat[g].reshape(3, 3).T @ axis) @ model.geom_aabb[g, 3:] for g in in_object])
        along = centres @ axis
        if (along + reach).max() - (along - reach).min() <= GRIPPER_SPAN:
            return self._position(self.obj)
        return centres[np.argmax(along)]

    def _position(self, name: str) -> np.ndarray:
        """A body's position, or a site's for a region (LIBERO's own object-state API)."""
        return np.array(self.env.object_states_dict[name].get_geom_state()["pos"])

    def _gripper(self) -> np.ndarray:
        return self.env.sim.data.site_xpos[self.robot.eef_site_id].copy()

    @property
    def done(self) -> bool:
        return self.phase >= len(PHASES)

    def _goal(self, phase: Phase) -> np.ndarray:
        obj, target = self._position(self.obj), self._position(self.target)
        if phase.name == "approach":
            return obj + self.offset + [0.0, 0.0, APPROACH_HEIGHT]
        if phase.name == "descend":
            return obj + self.offset
        if phase.name == "lift":
            return np.array([self.hold[0], self.hold[1], self.surface + CARRY_HEIGHT])
        if phase.name == "carry":
            return np.array([target[0] + self.offset[0], target[1] + self.offset[1], self.surface + CARRY_HEIGHT])
        if phase.name == "lower":
            if self.relation == "on":
                return target + self.offset + [0.0, 0.0, ON_CLEARANCE]
            return target + [self.offset[0], self.offset[1], RELEASE_HEIGHT]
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
    repo_id: str = field(default="", metadata={"help": "repo_id recorded in the dataset (default: local/<suite>)."})
    suite: str = field(default="libero_object", metadata={"help": f"LIBERO suite, one of {EXPERT_SUITES}."})
    task_ids: str = field(default="all", metadata={"help": "Comma list of task ids of the suite, or 'all'."})
    episodes_per_task: int = field(default=10, metadata={"help": "Successful episodes kept per task."})
    image_size: int = field(default=128, metadata={"help": "Square camera resolution in pixels (>= 32)."})
    max_episode_steps: int = field(default=400, metadata={"help": "Steps per attempt before it counts as failed."})
    max_attempts_per_episode: int = field(
        default=2, metadata={"help": "Give up on a task after episodes_per_task x this many attempts."}
    )
    init_states: str = field(
        default="fixed",
        metadata={
            "help": "Where each attempt's scene comes from: 'fixed', LIBERO's shipped initial states 49, 48, ... "
            "(episodes per task x attempts <= 50, disjoint from lerobot-eval's 0, 1, ... while the two do not "
            "meet); 'sampled', a new placement per attempt from LIBERO's sampler seeded by the attempt number "
            "(no cap; every shipped state stays held out for evaluation; each reset rebuilds the model)."
        },
    )
    action_noise: float = field(
        default=0.0,
        metadata={
            "help": "Std of Gaussian noise added to the executed translation (dx, dy, dz, in action units: 1 is "
            "5 cm per step) while the dataset records the expert's own action (noise injection, DART, Laskey "
            "et al. 2017): the data then shows the expert correcting small drifts, which a cloned policy meets "
            "in closed loop. Not in the grasp and release phases (the gripper closes or opens in place). "
            "0 (default): the expert's actions are executed as recorded."
        },
    )
    keep_failures: bool = field(default=False, metadata={"help": "Also keep episodes the expert did not finish."})
    overwrite: bool = field(default=False, metadata={"help": "Replace an existing dataset at --root."})

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if self.suite not in EXPERT_SUITES:
            raise ValueError(f"`suite` must be one of {EXPERT_SUITES} (the expert's tasks). Got {self.suite!r}.")
        self.repo_id = self.repo_id or f"local/{self.suite}"
        for name in ("episodes_per_task", "max_episode_steps", "max_attempts_per_episode"):
            check_number(f"--{name.replace('_', '-')}", getattr(self, name), 1, integer=True)
        check_number("--action-noise", self.action_noise, 0.0)
        if self.image_size < 32:
            raise ValueError(f"`image_size` must be >= 32. Got {self.image_size}.")
        if self.init_states not in INIT_STATE_MODES:
            raise ValueError(f"`init_states` must be one of {INIT_STATE_MODES}. Got {self.init_states!r}.")
        from lerobot_vla_ext.envs.libero import INIT_STATES_PER_TASK  # imports LeRobot's env configs: not at --help

        fixed_starts = self.episodes_per_task * self.max_attempts_per_episode
        if self.init_states == "fixed" and fixed_starts > INIT_STATES_PER_TASK:
            raise ValueError(
                f"`episodes_per_task` x `max_attempts_per_episode` = {fixed_starts} exceeds LIBERO's "
                f"{INIT_STATES_PER_TASK} initial states per task; lower one of them, or pass --init_states sampled."
            )
        if self.task_ids != "all":
            parts = [i.strip() for i in self.task_ids.split(",") if i.strip()]
            if not parts or any(not i.isdigit() or not 0 <= int(i) < 10 for i in parts):
                raise ValueError(f"`--task-ids` must be 'all' or a comma list of ids in 0..9. Got {self.task_ids!r}.")

    @property
    def ids(self) -> list[int]:
        return list(range(10)) if self.task_ids == "all" else [int(i) for i in self.task_ids.split(",")]


def _features(size: int) -> dict:
    features = {f"observation.images.{name}": image_feature(size, size) for name in CAMERAS.values()}
    features["observation.state"] = vector_feature(STATE_NAMES)
    features["action"] = vector_feature(ACTION_NAMES)
    return features


def make_env(suite_name: str, task_id: int, image_size: int, max_steps: int, sampled: bool = False):
    """LeRobot's LiberoEnv of one task, both cameras at `image_size`: soft resets from the fixed init states, or
    (`sampled`) hard resets that draw a new placement from the task's BDDL regions."""
    from lerobot.sim.integrations.libero import LiberoEnv, _get_suite

    return LiberoEnv(
        task_suite=_get_suite(suite_name),
        task_id=task_id,
        task_suite_name=suite_name,
        episode_length=max_steps,
        camera_name=",".join(CAMERAS),
        obs_type="pixels_agent_pos",
        observation_width=image_size,
        observation_height=image_size,
        init_states=not sampled,
        camera_name_mapping=CAMERAS,
        hard_reset=sampled,
    )


class FrameRecorder:
    """An env observation as lerobot-eval gives it to a policy (LeRobot's own functions), as dataset values."""

    def __call__(self, observation: dict) -> dict[str, np.ndarray]:
        from lerobot.envs.utils import prepare_canonical_observation
        from lerobot.sim.integrations.libero import canonical_observation

        # LeRobot's LocalVectorEnv maps each sub-env's observation, then lerobot-eval converts the batch
        processed = prepare_canonical_observation(_add_batch_dim(canonical_observation(observation)))
        frame = {}
        for name in CAMERAS.values():
            image = processed[f"observation.images.{name}"][0]  # (3, H, W) float in [0, 1]
            frame[f"observation.images.{name}"] = (image.permute(1, 2, 0) * 255).round().byte().numpy()
        frame["observation.state"] = processed["observation.state"][0].numpy().astype(np.float32)
        return frame


def _root_body(model, body: int, root: int) -> bool:
    """Whether `body` is `root` or hangs below it in the kinematic tree."""
    while body not in (root, 0):
        body = model.body_parentid[body]
    return body == root


def _add_batch_dim(value):
    if isinstance(value, dict):
        return {key: _add_batch_dim(item) for key, item in value.items()}
    return np.asarray(value)[None]


def make_libero_dataset(cfg: LiberoMakerConfig):
    """Write the dataset and return it (a `LeRobotDataset` at `cfg.root`); per-task expert success in its
    maker record. Raises RuntimeError (nothing written) when a task keeps fewer than `episodes_per_task`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_vla_ext.envs.libero import INIT_STATES_PER_TASK

    record: dict = {"maker": "libero", "options": asdict(cfg), "episodes": [], "failed_attempts": [], "tasks": {}}
    recorder = FrameRecorder()
    create = dict(repo_id=cfg.repo_id, fps=20, features=_features(cfg.image_size), robot_type="panda")
    with staged_dataset(cfg.root, cfg.overwrite, record, **create) as dataset:
        progress = tqdm(total=len(cfg.ids) * cfg.episodes_per_task, desc="libero episodes", unit="ep")
        sampled = cfg.init_states == "sampled"
        for task_id in cfg.ids:
            env = make_env(cfg.suite, task_id, cfg.image_size, cfg.max_episode_steps, sampled)

            def attempt(n: int, env=env, task_id=task_id) -> tuple[dict, bool]:
                last_state = INIT_STATES_PER_TASK - 1
                # sampled: a new scene from LIBERO's placement sampler, seeded by the attempt number; fixed: states
                # 49, 48, ..., disjoint from lerobot-eval's 0, 1, ...
                start = {"init_state": None, "placement_seed": n} if sampled else {"init_state": last_state - n}
                success, length = rollout(env, start["init_state"], cfg.max_episode_steps, recorder, dataset,
                                          seed=start.get("placement_seed"), action_noise=cfg.action_noise,
                                          noise_seed=n)  # fmt: skip
                return {"task_id": task_id, **start, "success": success, "length": length}, success

            started = time.perf_counter()
            try:
                attempts = collect_task_episodes(
                    dataset, record, attempt, cfg.episodes_per_task,
                    cfg.episodes_per_task * cfg.max_attempts_per_episode, cfg.keep_failures, progress,
                    expert=f"The LIBERO expert on {cfg.suite} task {task_id} ({env.task_description!r})",
                )  # fmt: skip
            except RuntimeError:
                env.close()
                raise
            summary = task_summary(record, "task_id", task_id, env.task_description, started)
            record["tasks"][str(task_id)] = summary
            logging.info("%s task %d: expert success %d/%d", cfg.suite, task_id, summary["successes"], attempts)
            env.close()
        progress.close()
    return LeRobotDataset(cfg.repo_id, root=cfg.root)


def pick_and_place(libero_env) -> tuple[str, str, str]:
    """(object, target, relation) of a one-step pick-and-place task, from its BDDL problem."""
    goal, interest = libero_env.parsed_problem["goal_state"], libero_env.obj_of_interest
    if len(goal) != 1 or goal[0][0] not in ("in", "on") or len(interest) != 2 or goal[0][1] != interest[0]:
        raise ValueError(
            f"The scripted expert does one pick-and-place ('in' or 'on' goal over two objects of interest); this "
            f"task's goal is {goal} with objects of interest {interest}."
        )
    return interest[0], interest[1], goal[0][0]


def rollout(
    env,
    init_state: int | None,
    max_steps: int,
    recorder=None,
    dataset=None,
    seed: int | None = None,
    action_noise: float = 0.0,
    noise_seed: int = 0,
) -> tuple[bool, int]:
    """One expert episode from LIBERO initial state `init_state`, or (None, an env made with `sampled`) from the
    placement LIBERO's sampler draws under `seed`; frames go to `dataset` when given. With `action_noise` > 0
    the env steps with the expert's translation plus N(0, action_noise^2) noise (generator seeded by
    `noise_seed`) outside the grasp and release phases, and the dataset records the expert's action."""
    if init_state is not None:
        env.init_state_id = init_state
    observation, _ = env.reset(seed=init_state if seed is None else seed)
    libero_env = env._env.env  # noqa: SLF001  (LIBERO's BDDL env: the privileged state the expert reads)
    expert = PickPlaceExpert(libero_env, *pick_and_place(libero_env))
    rng = np.random.default_rng(noise_seed)
    for step in range(max_steps):
        moving = not expert.done and PHASES[expert.phase].tolerance is not None  # not grasp / release
        action = expert.action()
        if dataset is not None:
            dataset.add_frame({**recorder(observation), "action": action, "task": env.task_description})
        executed = action
        if action_noise > 0 and moving:
            executed = action.copy()
            executed[:3] = np.clip(action[:3] + rng.normal(0.0, action_noise, 3), -1.0, 1.0)
        observation, _, terminated, truncated, info = env.step(executed)
        if info["is_success"]:
            return True, step + 1
        if terminated or truncated or expert.done:
            return False, step + 1
    return False, max_steps
