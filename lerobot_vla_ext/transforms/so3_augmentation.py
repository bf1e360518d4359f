"""SO(3) trajectory augmentation (MVP, paper 003 Sec. 3.2, eq. 5) as a LeRobot preprocessor step.

One rotation R per sample, the same for every time step of that sample (history and future chunk alike:
eq. 5 is time-invariant), applied by `lerobot_vla_ext.methods.action_layout.rotate_actions`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    DataProcessorPipeline,
    EnvTransition,
    NormalizerProcessorStep,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)

from lerobot_vla_ext.methods import so3
from lerobot_vla_ext.methods.action_layout import resolve_layout, rotate_actions
from lerobot_vla_ext.methods.distributed import data_parallel_rank

# Registry names are prefixed with the package; no "/" since LeRobot puts them into state file names.
SO3_STEP_NAME = "lerobot_vla_ext_so3_augmentation"


@ProcessorStepRegistry.register(SO3_STEP_NAME)
@dataclass
class SO3AugmentationStep(ProcessorStep):
    """MVP's SO(3) feedback-learning augmentation (eq. 5) for any LeRobot policy.

    Each sample gets one rotation R (`mode`, `max_angle_deg`), applied to every step of `action` (B, T, A)
    and of each `observation_action_keys` entry (past actions kept in the observation). It acts only on
    training batches: `enabled`, `training` and mode != "off", an action in the transition (LeRobot's
    inference never sends one) and autograd on (LeRobot's validation pass runs under no_grad).

    Place it before the normalizer (`insert_so3_augmentation`): R rotates physical vectors, and a per-dim
    normalization does not commute with R. The generator state is saved in `state_dict`, so `--resume`
    continues the rotation sequence; under W data-parallel ranks each rank draws W batches' rotations from
    the same stream and keeps its own block.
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
