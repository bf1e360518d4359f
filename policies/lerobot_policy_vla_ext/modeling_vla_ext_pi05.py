"""`vla_ext_pi05`: LeRobot's PI05 model and policy with configurable backbone sizes.

Only construction differs from LeRobot: `PI05Pytorch.__init__` and `PI05Policy.__init__` name their
submodule classes and Gemma variants directly, so both are re-stated here with the classes as attributes
(`paligemma_with_expert_class`, `model_class`). The module tree and parameter names are LeRobot's
(tests/test_vla_ext_pi05.py compares them with LeRobot's PI05 on the meta device); forward, sampling,
preprocessing and the key fixes for openpi checkpoints are inherited.

Loading (`from_pretrained`) differs on purpose: LeRobot's PI05 prints and carries on without weights when
keys do not match; here every checkpoint key must load, and the only parameters allowed to be missing are
the ones a subclass adds (`new_parameter_prefixes`, e.g. GateFlow's), which are logged as newly initialized.
"""

from __future__ import annotations

import logging
from typing import ClassVar

import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.import_utils import require_package
from safetensors.torch import load_file
from torch import nn

from lerobot_vla_ext.tiny import ConfigurablePaliGemmaWithExpert, gemma_config, tokenizer_vocab_size

from .configuration_vla_ext_pi05 import VLAExtPI05Config

logger = logging.getLogger(__name__)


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


class VLAExtPI05Policy(PI05Policy):
    """LeRobot's PI05Policy around `model_class` (VLAExtPI05Pytorch here, GFVLAPytorch in GF-VLA)."""

    config_class = VLAExtPI05Config
    name = "vla_ext_pi05"
    model_class: ClassVar[type[PI05Pytorch]] = VLAExtPI05Pytorch
    # State-dict key prefixes of parameters a base (pi0.5) checkpoint lacks; loading initializes them fresh.
    new_parameter_prefixes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: VLAExtPI05Config, **kwargs):
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)  # PI05Policy.__init__ would build LeRobot's PI05Pytorch
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = self.model_class(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """PreTrainedPolicy's loading (local folder or hub repo) with `_load_as_safetensor` below.

        `pretrained_name_or_path` may hold a pi0.5 / vla_ext_pi05 / gf_vla checkpoint; `config` (e.g. from
        `--policy.type=gf_vla --policy.pretrained_path=...`) decides what is built.
        """
        return PreTrainedPolicy.from_pretrained.__func__(cls, pretrained_name_or_path, config=config, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        state_dict = load_file(model_file, device=str(map_location) if map_location else "cpu")
        state_dict = model._fix_pytorch_state_dict_keys(state_dict, model.config)  # openpi / older LeRobot names
        state_dict = {key if key.startswith("model.") else f"model.{key}": value for key, value in state_dict.items()}
        missing, unexpected = model.load_state_dict(state_dict, strict=False)
        new = [key for key in missing if cls.new_parameter_prefixes and key.startswith(cls.new_parameter_prefixes)]
        absent = sorted(set(missing) - set(new))
        if absent or unexpected:
            raise ValueError(
                f"Checkpoint {model_file} does not match `{cls.name}` "
                f"({model.config.paligemma_variant} + {model.config.action_expert_variant}, "
                f"{model.config.vision_variant}, tokenizer {model.config.tokenizer_name}): "
                f"{len(absent)} missing keys {absent[:5]}, {len(unexpected)} unexpected keys {sorted(unexpected)[:5]}."
            )
        if new:
            logger.info("Initialized %d tensors new to the checkpoint: %s", len(new), ", ".join(sorted(new)))
        return model
