"""`vla_ext_pi0`: LeRobot's PI0 model and policy with configurable backbone sizes (see modeling_vla_ext_pi05)."""

from __future__ import annotations

from typing import ClassVar

import torch
from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from torch import nn

from lerobot_vla_ext.tiny import ConfigurablePI0PaliGemmaWithExpert, gemma_config, tokenizer_vocab_size

from .configuration_vla_ext_pi0 import VLAExtPI0Config
from .pi_common import ConfigurableSizesPolicy


class VLAExtPI0Pytorch(PI0Pytorch):
    """PI0Pytorch with sizes from the config; the attributes set here are exactly those of
    `PI0Pytorch.__init__` (state_proj and the action-time MLP of pi0 included)."""

    paligemma_with_expert_class: ClassVar[type] = ConfigurablePI0PaliGemmaWithExpert

    def __init__(self, config: VLAExtPI0Config, rtc_processor=None):
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        expert = gemma_config(config.action_expert_variant)
        self.paligemma_with_expert = self.paligemma_with_expert_class(
            gemma_config(config.paligemma_variant),
            expert,
            vision_variant=config.vision_variant,
            vocab_size=tokenizer_vocab_size(config.tokenizer_name),
            use_adarms=(False, False),
            precision=config.dtype,
            image_size=config.image_resolution[0],
            freeze_vision_encoder=config.freeze_vision_encoder,
            train_expert_only=config.train_expert_only,
        )
        self.action_in_proj = nn.Linear(config.max_action_dim, expert.width)
        self.action_out_proj = nn.Linear(expert.width, config.max_action_dim)
        self.state_proj = nn.Linear(config.max_state_dim, expert.width)
        self.action_time_mlp_in = nn.Linear(2 * expert.width, expert.width)
        self.action_time_mlp_out = nn.Linear(expert.width, expert.width)
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)


class VLAExtPI0Policy(ConfigurableSizesPolicy, PI0Policy):
    """LeRobot's PI0Policy around `model_class`."""

    config_class = VLAExtPI0Config
    name = "vla_ext_pi0"
    model_class: ClassVar[type[PI0Pytorch]] = VLAExtPI0Pytorch
