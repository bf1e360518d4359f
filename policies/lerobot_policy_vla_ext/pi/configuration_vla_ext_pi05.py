"""`vla_ext_pi05`: LeRobot's PI05, unchanged, with backbone sizes and tokenizer as config fields.

This is the pi0.5 baseline GF-VLA is compared against, and GF-VLA's parent: with LeRobot's sizes
(gemma_2b + gemma_300m + SigLIP so400m, the PaliGemma tokenizer: the defaults) it builds the module tree of
`--policy.type=pi05`, parameter names included, so pi0.5 checkpoints load into it. The sizes of
`lerobot_vla_ext.backbones.pi_sizes` (`--policy.paligemma_size=gemma_tiny ...`) and the offline byte
tokenizer make it trainable on a CPU without the hub.
"""

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_vla_ext.backbones.pi_sizes import PiSizeFields, check_pi_config
from lerobot_vla_ext.schedules import ScheduleFields


@PreTrainedConfig.register_subclass("vla_ext_pi05")
@dataclass
class VLAExtPI05Config(PiSizeFields, ScheduleFields, PI05Config):
    # What the saved processors depend on (see VLAExtPI0Config.processor_fields).
    processor_fields: ClassVar[tuple[str, ...]] = (
        "text_tokenizer_name", "tokenizer_max_length", "use_relative_actions", "relative_exclude_joints",
        "discrete_state_input", "max_state_dim",
    )  # fmt: skip

    # True: LeRobot's pi0.5 prompt "Task: ..., State: <256-bin discretized state>;\nAction: ". False: openpi's
    # `discrete_state_input=False` (the task text and "\n" only; pi0.5 then sees no state at all).
    discrete_state_input: bool = True

    def __post_init__(self):
        check_pi_config(self)  # our fields, and LeRobot's checks with messages naming the flag
        self.check_schedule()
        super().__post_init__()  # PI05Config's own
