"""`vla_ext_pi05`: LeRobot's PI05 model and policy with configurable backbone sizes.

Only construction differs from LeRobot: `PI05Pytorch.__init__` and `PI05Policy.__init__` name their
submodule classes and Gemma variants directly, so both are re-stated with the classes as attributes
(`paligemma_with_expert_class` here, `model_class` in pi_common.py). The module tree and parameter names
are LeRobot's (tests/test_gf_vla.py compares them with LeRobot's PI05 on the meta device); forward,
sampling, preprocessing and the key fixes for openpi checkpoints are inherited. Loading is strict
(pi_common.py).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from torch import nn

from lerobot_vla_ext.tiny import ConfigurablePaliGemmaWithExpert, gemma_config, tokenizer_vocab_size

from .configuration_vla_ext_pi05 import VLAExtPI05Config
from .pi_common import ConfigurableSizesPolicy


class VLAExtPI05Pytorch(PI05Pytorch):
    """PI05Pytorch with sizes from the config (`paligemma_variant`, `action_expert_variant`, `vision_variant`,
    `tokenizer_name`); the attributes set here are exactly those of `PI05Pytorch.__init__`."""

    paligemma_with_expert_class: ClassVar[type[ConfigurablePaliGemmaWithExpert]] = ConfigurablePaliGemmaWithExpert

    def __init__(self, config: VLAExtPI05Config, rtc_processor=None):
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        expert = gemma_config(config.action_expert_variant)
        self.paligemma_with_expert = self.paligemma_with_expert_class(
            gemma_config(config.paligemma_variant),
            expert,
            vision_variant=config.vision_variant,
            vocab_size=tokenizer_vocab_size(config.tokenizer_name),
            use_adarms=(False, True),
            precision=config.dtype,
            image_size=config.image_resolution[0],
            freeze_vision_encoder=config.freeze_vision_encoder,
            train_expert_only=config.train_expert_only,
        )
        self.action_in_proj = nn.Linear(config.max_action_dim, expert.width)
        self.action_out_proj = nn.Linear(expert.width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(expert.width, expert.width)
        self.time_mlp_out = nn.Linear(expert.width, expert.width)
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)


class VLAExtPI05Policy(ConfigurableSizesPolicy, PI05Policy):
    """LeRobot's PI05Policy around `model_class` (VLAExtPI05Pytorch here, GFVLAPytorch in GF-VLA)."""

    config_class = VLAExtPI05Config
    name = "vla_ext_pi05"
    model_class: ClassVar[type[PI05Pytorch]] = VLAExtPI05Pytorch
