"""`vla_ext_pi0`: LeRobot's PI0, unchanged, with backbone sizes and tokenizer as config fields.

With LeRobot's sizes (the defaults) it builds the module tree of `--policy.type=pi0`, parameter names included,
so pi0 checkpoints load into it; the tiny variants of `lerobot_vla_ext.tiny` make it trainable on a CPU
without the hub. It is the base of `swol_pi0`.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config

from lerobot_vla_ext.backbones.pi_sizes import check_pi_config
from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER


@PreTrainedConfig.register_subclass("vla_ext_pi0")
@dataclass
class VLAExtPI0Config(PI0Config):
    # Sizes and tokenizer: see VLAExtPI05Config (same fields, same choices).
    vision_variant: str = "siglip_so400m"
    tokenizer_name: str = PALIGEMMA_TOKENIZER

    def __post_init__(self):
        # PI0Config.__post_init__ accepts only LeRobot's two variant names; check_pi_config repeats its checks.
        PreTrainedConfig.__post_init__(self)
        check_pi_config(self)
