"""`vla_ext_pi0`: LeRobot's PI0, unchanged, with backbone sizes and tokenizer as config fields.

With LeRobot's sizes (the defaults) it builds the module tree of `--policy.type=pi0`, parameter names included,
so pi0 checkpoints load into it; the sizes of `lerobot_vla_ext.backbones.pi_sizes` make it trainable on a CPU
without the hub. It is the base of `swol_pi0`.
"""

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config

from lerobot_vla_ext.backbones.pi_sizes import PiSizeFields, check_pi_config
from lerobot_vla_ext.schedules import ScheduleFields


@PreTrainedConfig.register_subclass("vla_ext_pi0")
@dataclass
class VLAExtPI0Config(PiSizeFields, ScheduleFields, PI0Config):
    # What the saved processors depend on (beyond features, stats and norm map, which lerobot-train passes
    # anew): starting from a checkpoint whose values differ is refused (lerobot_vla_ext.checkpoints).
    processor_fields: ClassVar[tuple[str, ...]] = (
        "text_tokenizer_name", "tokenizer_max_length", "use_relative_actions", "relative_exclude_joints",
    )  # fmt: skip

    def __post_init__(self):
        check_pi_config(self)  # our fields, and LeRobot's checks with messages naming the flag
        self.check_schedule()
        super().__post_init__()  # PI0Config's own
