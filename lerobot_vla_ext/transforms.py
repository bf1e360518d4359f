"""LeRobot processor steps: SO(3) trajectory augmentation (MVP, paper 003 Sec. 3.2, eq. 5) and perturbations.

Rotating the action frame by R maps each action's translation d to R d and its rotation to R dR R^T
(for a rotation vector w: w -> R w); gripper and any other dims are untouched. One R per sample, the same
for every time step of that sample (history and future chunk alike: eq. 5 is time-invariant).

Layouts name which dims are what (`ACTION_LAYOUTS`, or an `ActionLayout` of your own):
    xyz_gripper         [dx, dy, dz, gripper]                       MetaWorld
    xyz_rotvec_gripper  [dx, dy, dz, rx, ry, rz, gripper]           LIBERO (axis-angle)
    xyz_rpy_gripper     [dx, dy, dz, droll, dpitch, dyaw, gripper]  CogACT / MVP (extrinsic xyz, see so3)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    DataProcessorPipeline,
    EnvTransition,
    NormalizerProcessorStep,
    ObservationProcessorStep,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.utils.constants import OBS_IMAGE, OBS_STATE

from lerobot_vla_ext import perturbations, so3

ROTATION_REPRS = ("rotvec", "rpy")
# Registry names are prefixed with the package; no "/" since LeRobot puts them into state file names.
SO3_STEP_NAME = "lerobot_vla_ext_so3_augmentation"
PERTURBATION_STEP_NAME = "lerobot_vla_ext_nonstationary_perturbation"


@dataclass(frozen=True)
class ActionLayout:
    """Where the 3-D translation and rotation parts sit in an action vector of `dim` entries.

    `translation_start` / `rotation_start` index the first of three consecutive dims (None: absent);
    `rotation_repr` is "rotvec" (axis-angle, radians) or "rpy" (extrinsic roll-pitch-yaw, radians).
    """

    dim: int
    translation_start: int | None = 0
    rotation_start: int | None = None
    rotation_repr: str = "rotvec"

    def __post_init__(self) -> None:
        if self.rotation_repr not in ROTATION_REPRS:
            raise ValueError(f"`rotation_repr` must be one of {ROTATION_REPRS}. Got {self.rotation_repr!r}.")
        parts = {"translation_start": self.translation_start, "rotation_start": self.rotation_start}
        for name, start in parts.items():
            if start is not None and not 0 <= start <= self.dim - 3:
                raise ValueError(f"`{name}`={start} needs 3 dims inside an action of dim {self.dim}.")
        starts = [s for s in parts.values() if s is not None]
        if len(starts) == 2 and abs(starts[0] - starts[1]) < 3:
            raise ValueError(f"Translation and rotation dims overlap: {parts}.")

    def check(self, action_dim: int, key: str = "action") -> None:
        if action_dim != self.dim:
            raise ValueError(
                f"Action layout {self} expects `{key}` of dim {self.dim}, got dim {action_dim}. "
                f"Choose a layout matching the dataset's actions (presets: {sorted(ACTION_LAYOUTS)})."
            )


ACTION_LAYOUTS: dict[str, ActionLayout] = {
    "xyz_gripper": ActionLayout(dim=4, translation_start=0),
    "xyz_rotvec_gripper": ActionLayout(dim=7, translation_start=0, rotation_start=3, rotation_repr="rotvec"),
    "xyz_rpy_gripper": ActionLayout(dim=7, translation_start=0, rotation_start=3, rotation_repr="rpy"),
}


def rotate_actions(actions: torch.Tensor, rotation: torch.Tensor, layout: ActionLayout) -> torch.Tensor:
    """Express actions in a frame rotated by R (eq. 5).

    Args:
        actions: (B, T, A) or (B, A) actions laid out by `layout` (A == layout.dim).
        rotation: (B, 3, 3) one rotation per sample, applied to all T steps of that sample.
    Returns:
        A new tensor shaped like `actions`: d -> R d; rotvec w -> R w; rpy: dR -> R dR R^T.
    """
    layout.check(actions.shape[-1])
    squeeze = actions.ndim == 2
    x = actions.unsqueeze(1) if squeeze else actions  # (B, T, A)
    if x.ndim != 3 or rotation.shape != (x.shape[0], 3, 3):
        raise ValueError(
            f"`actions` must be (B, T, A) or (B, A) and `rotation` (B, 3, 3). Got {tuple(actions.shape)} and "
            f"{tuple(rotation.shape)}."
        )
    rotation = rotation.to(x.dtype)
    out = x.clone()
    if layout.translation_start is not None:
        t = slice(layout.translation_start, layout.translation_start + 3)
        out[..., t] = torch.einsum("bij,btj->bti", rotation, x[..., t])  # d -> R d
    if layout.rotation_start is not None:
        r = slice(layout.rotation_start, layout.rotation_start + 3)
        if layout.rotation_repr == "rotvec":
            out[..., r] = torch.einsum("bij,btj->bti", rotation, x[..., r])  # w -> R w
        else:
            delta = so3.rpy_to_matrix(x[..., r])  # (B, T, 3, 3)
            conjugated = rotation[:, None] @ delta @ rotation[:, None].transpose(-1, -2)  # R dR R^T
            out[..., r] = so3.matrix_to_rpy(conjugated)
    return out.squeeze(1) if squeeze else out


def resolve_layout(action_layout: str | dict | ActionLayout, field_name: str = "action_layout") -> ActionLayout:
    """An `ActionLayout` from a preset name (`ACTION_LAYOUTS`), a dict of its fields, or a layout."""
    if isinstance(action_layout, ActionLayout):
        return action_layout
    if isinstance(action_layout, dict):
        return ActionLayout(**action_layout)
    if action_layout not in ACTION_LAYOUTS:
        raise ValueError(
            f"`{field_name}` must be a preset in {sorted(ACTION_LAYOUTS)} or a dict of ActionLayout fields. "
            f"Got {action_layout!r}."
        )
    return ACTION_LAYOUTS[action_layout]


def data_parallel_rank() -> tuple[int, int]:
    """(rank, world size) of the initialized torch.distributed process group; (0, 1) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


@ProcessorStepRegistry.register(SO3_STEP_NAME)
@dataclass
class SO3AugmentationStep(ProcessorStep):
    """SO(3) feedback-learning augmentation (MVP eq. 5) as a preprocessor step, for any LeRobot policy.

    Each sample of the batch gets one rotation R (`mode`, `max_angle_deg`), applied by `rotate_actions` to
    every time step of `action` (B, T, A) -- history and future chunk when the policy's action delta indices
    hold both -- and of each key in `observation_action_keys` (past actions kept in the observation).

    When it acts (training only): all of
      1. `enabled` and `training` are True and `mode` != "off" (`set_so3_training(pipeline, False)` flips
         `training` for evaluation code of your own);
      2. the transition carries an action: LeRobot never sends one through the preprocessor at inference
         (`select_action` gets observations only), so a checkpoint's preprocessor, which records this step,
         leaves inference untouched;
      3. autograd is enabled: LeRobot's validation pass (`--eval_steps`) and any evaluation under
         `torch.no_grad()` / `torch.inference_mode()` see the actions unrotated.

    Before normalization (`insert_so3_augmentation` puts it there): R acts on physical vectors, d -> R d.
    A per-dim normalization (x - mean) / std does not commute with R unless the three scales are equal,
    so rotating normalized values would rotate a distorted vector. The normalizer then maps R d with the
    dataset's (unrotated) statistics, as it would map any other action.

    The generator state is part of `state_dict`, so a resumed run continues the same rotation sequence.
    Under data parallelism (an initialized process group of W ranks) every rank draws the rotations of W
    batches from the same stream and keeps its own block: the generators stay in step (the main process's
    saved state is every rank's), and the ranks' samples get different rotations, as one process drawing for
    the global batch would give them.
    """

    enabled: bool = True
    mode: str = "z"
    max_angle_deg: float = 45.0
    action_layout: str | dict = "xyz_rotvec_gripper"
    observation_action_keys: list[str] = field(default_factory=list)
    seed: int = 0
    training: bool = True

    def __post_init__(self) -> None:
        if self.mode not in so3.AXIS_MODES:
            raise ValueError(f"`mode` must be one of {so3.AXIS_MODES}. Got {self.mode!r}.")
        if not 0.0 <= self.max_angle_deg <= 180.0:
            raise ValueError(f"`max_angle_deg` must be in [0, 180]. Got {self.max_angle_deg}.")
        self.layout = resolve_layout(self.action_layout)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.last_rotation: torch.Tensor | None = None  # (B, 3, 3) of the last augmented batch

    def is_active(self, transition: EnvTransition) -> bool:
        return (
            self.enabled
            and self.training
            and self.mode != "off"
            and transition.get(TransitionKey.ACTION) is not None
            and torch.is_grad_enabled()
        )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if not self.is_active(transition):
            return transition
        action = transition[TransitionKey.ACTION]
        self.layout.check(action.shape[-1])
        batch, (rank, world) = action.shape[0], data_parallel_rank()
        rotation = so3.sample_rotations(world * batch, self.mode, self.max_angle_deg, generator=self.generator)
        rotation = rotation[rank * batch : (rank + 1) * batch].to(action.device)
        new = dict(transition)
        new[TransitionKey.ACTION] = rotate_actions(action, rotation, self.layout)
        if self.observation_action_keys:
            observation = dict(new[TransitionKey.OBSERVATION])
            for key in self.observation_action_keys:
                if key not in observation:
                    raise KeyError(f"`observation_action_keys` names {key!r}, absent from {sorted(observation)}.")
                self.layout.check(observation[key].shape[-1], key=key)
                observation[key] = rotate_actions(observation[key], rotation, self.layout)
            new[TransitionKey.OBSERVATION] = observation
        self.last_rotation = rotation
        return new

    def get_config(self) -> dict[str, Any]:
        return {
            "enabled": self.enabled,
            "mode": self.mode,
            "max_angle_deg": self.max_angle_deg,
            "action_layout": self.action_layout if isinstance(self.action_layout, str) else asdict(self.layout),
            "observation_action_keys": list(self.observation_action_keys),
            "seed": self.seed,
            "training": self.training,
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"generator_state": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.generator.set_state(state["generator_state"].to(torch.uint8))

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # shapes and types unchanged


def rotation_covering_stats(stats: dict, layout: ActionLayout | str, mode: str) -> dict:
    """Action stats whose per-dim ranges survive the rotations of `mode` (for normalizing after SO(3) aug.).

    Per-dim quantiles of unrotated data do not bound rotated data: a dim that is nearly constant (q01 = q99)
    becomes a mix of dims after R and normalizes to huge values. Each rotated block (translation; rotation
    vector) therefore gets one symmetric range +-r on all the dims R mixes (x, y for "z"; x, y, z otherwise),
    r = the norm of the block's per-dim bounds max(|low|, |high|), for q01/q99 and min/max. R preserves the
    norm, so every rotation of a training action inside the per-dim bounds stays inside +-r. Other dims
    (gripper, z under "z") keep their stats. rpy blocks are treated like rotation vectors (exact for small
    angles). Returns a new dict; `stats` is not modified.
    """
    if mode == "off":
        return stats
    layout = ACTION_LAYOUTS[layout] if isinstance(layout, str) else layout
    action = {key: torch.as_tensor(value, dtype=torch.float32).clone() for key, value in stats.items()}
    mixed = 2 if mode == "z" else 3
    for start in (layout.translation_start, layout.rotation_start):
        if start is None:
            continue
        dims = slice(start, start + mixed)
        for low_key, high_key in (("q01", "q99"), ("min", "max")):
            if low_key in action and high_key in action:
                bound = torch.maximum(action[low_key][dims].abs(), action[high_key][dims].abs())
                radius = bound.norm()
                action[low_key][dims], action[high_key][dims] = -radius, radius
    return action


def insert_so3_augmentation(preprocessor: DataProcessorPipeline, step: SO3AugmentationStep) -> int:
    """Insert `step` right before the preprocessor's first normalizer (see the step's docstring); returns its index.

    A pipeline without a `NormalizerProcessorStep` gets it appended last (its actions stay physical).
    """
    steps = list(preprocessor.steps)
    index = next((i for i, s in enumerate(steps) if isinstance(s, NormalizerProcessorStep)), len(steps))
    steps.insert(index, step)
    preprocessor.steps = steps
    return index


def set_so3_training(pipeline: DataProcessorPipeline, training: bool) -> None:
    """Switch every `SO3AugmentationStep` of `pipeline` to training (on) or evaluation (off)."""
    for step in pipeline.steps:
        if isinstance(step, SO3AugmentationStep):
            step.training = training


@ProcessorStepRegistry.register(PERTURBATION_STEP_NAME)
@dataclass
class NonStationaryPerturbationStep(ObservationProcessorStep):
    """The non-stationary perturbation (`lerobot_vla_ext.perturbations`) on LeRobot-format observations.

    For processor pipelines without a gym env (a robot's observation pipeline, a custom rollout loop); with
    ``lerobot-eval`` use ``--env.perturbation.*``, whose gym wrappers know each sub-env's episode boundaries.
    Images are float (B, C, H, W) in [0, 1] (keys starting with `image_prefix`), the state (B, D) is
    `state_key`. Each batch row is one env: it draws its own coefficients at the first call after `reset()`
    (call the pipeline's `reset()` at each episode start) and t counts calls since then. Episode e of a run
    draws from a generator seeded by (seed, e), so runs with the same seed are identical.
    """

    kind: str = "cosine"
    mean: float = 0.01
    std: float = 0.5
    per_dim: bool = False
    modalities: list[str] = field(default_factory=lambda: list(perturbations.MODALITIES))
    time_unit: str = "step"
    fps: float | None = None
    seed: int = 0
    image_prefix: str = OBS_IMAGE
    state_key: str = OBS_STATE

    def __post_init__(self) -> None:
        self.config = perturbations.PerturbationConfig(
            kind=self.kind,
            mean=self.mean,
            std=self.std,
            per_dim=self.per_dim,
            modalities=list(self.modalities),
            time_unit=self.time_unit,
            seed=self.seed,
        )
        if self.time_unit == "second" and not self.fps:
            raise ValueError("`time_unit`='second' needs `fps` (the control frequency). Got none.")
        self._episode = 0
        self._step = 0
        self._coefficients: dict[str, torch.Tensor] = {}  # modality -> (4, B, n)

    def reset(self) -> None:
        self._episode += 1
        self._step = 0
        self._coefficients = {}

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if not self.config.active:
            return observation
        image_keys = [k for k in observation if k.startswith(self.image_prefix)] if "image" in self.modalities else []
        state_keys = [self.state_key] if "state" in self.modalities and self.state_key in observation else []
        if not self._coefficients:
            self._coefficients = self._draw(observation, image_keys, state_keys)
        batch = next(iter(self._coefficients.values())).shape[1]
        for key in image_keys + state_keys:
            if observation[key].shape[0] != batch:
                raise ValueError(
                    f"`{key}` has batch size {observation[key].shape[0]} but this episode's coefficients were "
                    f"drawn for {batch} envs. Call the pipeline's reset() at each episode start."
                )
        t = self._step / self.fps if self.time_unit == "second" else float(self._step)
        self._step += 1
        observation = dict(observation)
        for key in image_keys:
            image = observation[key]
            delta = perturbations.offset(self._coefficients["image"].to(image), t, self.kind)  # (B, n)
            observation[key] = (image + delta[:, :, None, None]).clamp(0.0, 1.0)
        for key in state_keys:
            state = observation[key]
            observation[key] = state + perturbations.offset(self._coefficients["state"].to(state), t, self.kind)
        return observation

    def _draw(self, observation: dict[str, Any], image_keys: list[str], state_keys: list[str]) -> dict:
        rng = np.random.default_rng([self.seed, self._episode])
        sizes = {}
        if image_keys:
            sizes["image"] = observation[image_keys[0]].shape[1]  # channels
        if state_keys:
            sizes["state"] = observation[state_keys[0]].shape[-1]
        batch = next(iter(observation[k] for k in image_keys + state_keys)).shape[0]
        return {
            modality: torch.as_tensor(
                np.stack([perturbations.draw_coefficients(rng, self.config, n) for _ in range(batch)]),
                dtype=torch.float32,
            ).transpose(0, 1)  # (4, B, n): offset() unpacks c1..c4 along dim 0
            for modality, n in sizes.items()
        }

    def get_config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
