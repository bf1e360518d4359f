"""`vla_ext_pi05`: LeRobot's PI05 model and policy with configurable backbone sizes.

Only construction differs from LeRobot: `PI05Pytorch.__init__` and `PI05Policy.__init__` name their
submodule classes and Gemma variants directly, so both are re-stated with the classes as attributes
(`paligemma_with_expert_class` here, `model_class` in pi_common.py). The module tree and parameter names
are LeRobot's (tests/test_gf_vla.py compares them with LeRobot's PI05 on the meta device); forward,
sampling, preprocessing and the key fixes for openpi checkpoints are inherited. Loading is strict
(pi_common.py).
"""


from typing import ClassVar

from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from torch import nn

from lerobot_vla_ext.backbones.pi_sizes import ConfigurablePaliGemmaWithExpert

from .configuration_vla_ext_pi05 import VLAExtPI05Config
from .pi_common import ConfigurableSizesPolicy, build_pi_backbone, finish_pi_model


class VLAExtPI05Pytorch(PI05Pytorch):
    """PI05Pytorch with sizes from the config (`paligemma_size`, `action_expert_size`, `vision_variant`,
    `text_tokenizer_name`); the attributes set here are exactly those of `PI05Pytorch.__init__`."""

    paligemma_with_expert_class: ClassVar[type[ConfigurablePaliGemmaWithExpert]] = ConfigurablePaliGemmaWithExpert

    def __init__(self, config: VLAExtPI05Config, rtc_processor=None):
        expert = build_pi_backbone(self, config, rtc_processor, use_adarms=(False, True))
        self.time_mlp_in = nn.Linear(expert.width, expert.width)
        self.time_mlp_out = nn.Linear(expert.width, expert.width)
        # pi0.5's proprioceptive memory (LeRobot 0.7's `use_proprioceptive_memory`) projects into the VLM's width
        vlm_width = config.vlm_gemma.width
        self.proprio_history_proj = (
            nn.Linear(config.max_state_dim, vlm_width) if config.use_proprioceptive_memory else None
        )
        finish_pi_model(self, config)


class VLAExtPI05Policy(ConfigurableSizesPolicy, PI05Policy):
    """LeRobot's PI05Policy around `model_class` (VLAExtPI05Pytorch here, GFVLAPytorch in GF-VLA)."""

    config_class = VLAExtPI05Config
    name = "vla_ext_pi05"
    model_class: ClassVar[type[PI05Pytorch]] = VLAExtPI05Pytorch

    def __init__(self, config: VLAExtPI05Config, **kwargs):
        super().__init__(config, **kwargs)
