"""LeRobot processor steps usable with any policy (importing this package registers them).

SO3AugmentationStep            MVP's SO(3) trajectory augmentation (training batches only)
NonStationaryPerturbationStep  GateFlow's perturbation signal on LeRobot-format observations
SWOLSplitFutureStep, SWOLFuturePromptStep   SWOL's observation at t + c (training batches only)
"""

from lerobot_vla_ext.transforms.perturbation import PERTURBATION_STEP_NAME, NonStationaryPerturbationStep
from lerobot_vla_ext.transforms.so3_augmentation import (
    SO3_STEP_NAME,
    SO3AugmentationStep,
    insert_so3_augmentation,
    set_so3_training,
)
from lerobot_vla_ext.transforms.swol import SWOLFuturePromptStep, SWOLSplitFutureStep

__all__ = [
    "PERTURBATION_STEP_NAME",
    "SO3_STEP_NAME",
    "NonStationaryPerturbationStep",
    "SO3AugmentationStep",
    "SWOLFuturePromptStep",
    "SWOLSplitFutureStep",
    "insert_so3_augmentation",
    "set_so3_training",
]
