"""`vla_ext_pi0`: LeRobot's PI0 model and policy with configurable backbone sizes (see modeling_vla_ext_pi05)."""


from typing import ClassVar

from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from torch import nn

from lerobot_vla_ext.backbones.pi_sizes import ConfigurablePI0PaliGemmaWithExpert

from .configuration_vla_ext_pi0 import VLAExtPI0Config
from .pi_common import ConfigurableSizesPolicy, build_pi_backbone, finish_pi_model


class VLAExtPI0Pytorch(PI0Pytorch):
    """PI0Pytorch with sizes from the config; the attributes set here are exactly those of
    `PI0Pytorch.__init__` (state_proj and the action-time MLP of pi0 included)."""

    paligemma_with_expert_class: ClassVar[type] = ConfigurablePI0PaliGemmaWithExpert

    def __init__(self, config: VLAExtPI0Config, rtc_processor=None):
        expert = build_pi_backbone(self, config, rtc_processor, use_adarms=(False, False))
        self.state_proj = nn.Linear(config.max_state_dim, expert.width)
        self.action_time_mlp_in = nn.Linear(2 * expert.width, expert.width)
        self.action_time_mlp_out = nn.Linear(expert.width, expert.width)
        finish_pi_model(self, config)


class VLAExtPI0Policy(ConfigurableSizesPolicy, PI0Policy):
    """LeRobot's PI0Policy around `model_class`."""

    config_class = VLAExtPI0Config
    name = "vla_ext_pi0"
    model_class: ClassVar[type[PI0Pytorch]] = VLAExtPI0Pytorch

    def __init__(self, config: VLAExtPI0Config, **kwargs):
        super().__init__(config, **kwargs)
