"""`vla_ext_pi05`: LeRobot's PI05, unchanged, with backbone sizes and tokenizer as config fields.

This is the pi0.5 baseline GF-VLA is compared against, and GF-VLA's parent: with LeRobot's sizes
(gemma_2b + gemma_300m + SigLIP so400m, the PaliGemma tokenizer: the defaults) it builds the module tree of
`--policy.type=pi05`, parameter names included, so pi0.5 checkpoints load into it. The tiny variants of
`lerobot_vla_ext.tiny` (and the offline byte tokenizer) make it trainable on a CPU without the hub.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_vla_ext.backbones.pi_sizes import check_pi_config
from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER


@PreTrainedConfig.register_subclass("vla_ext_pi05")
@dataclass
class VLAExtPI05Config(PI05Config):
    # Gemma variants: LeRobot's "gemma_2b" / "gemma_300m" or lerobot_vla_ext.tiny.GEMMA_VARIANTS
    # ("gemma_tiny" + "gemma_tiny_expert", "gemma_small" + "gemma_small_expert"). The pair must share depth
    # and head_dim (joint attention).
    # SigLIP tower: "siglip_so400m" (LeRobot's) or "siglip_tiny" / "siglip_small" (8 px patches).
    vision_variant: str = "siglip_so400m"
    # Hub tokenizer name (LeRobot's PaliGemma tokenizer) or "lerobot_vla_ext/byte-tokenizer" (offline, 260
    # tokens; the language embedding then has 260 rows instead of PaliGemma's 257,152).
    tokenizer_name: str = PALIGEMMA_TOKENIZER
    # True: LeRobot's pi0.5 prompt "Task: ..., State: <256-bin discretized state>;\nAction: ". False: openpi's
    # `discrete_state_input=False` (the task text and "\n" only; pi0.5 then sees no state at all).
    discrete_state_input: bool = True

    def __post_init__(self):
        # PI05Config.__post_init__ accepts only LeRobot's two variant names; check_pi_config repeats its checks.
        PreTrainedConfig.__post_init__(self)
        check_pi_config(self)
