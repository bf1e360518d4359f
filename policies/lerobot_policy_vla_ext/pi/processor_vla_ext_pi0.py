"""Pre/post-processing for `vla_ext_pi0`: LeRobot's PI0 pipeline, step for step, with the tokenizer step built
from `config.text_tokenizer_name` (our offline byte tokenizer, or LeRobot's hub tokenizer)."""

from typing import Any

import torch
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    make_default_policy_processor_steps,
)

from lerobot_vla_ext.backbones.tokenizers import make_tokenizer_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook

from .configuration_vla_ext_pi0 import VLAExtPI0Config
from .pi_processors import pi_pipelines, relative_actions_step


def make_vla_ext_pi0_pre_post_processors(
    config: VLAExtPI0Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's `make_pi0_pre_post_processors` order: rename, batch, newline, tokenize, device, relative,
    normalize | unnormalize, absolute, cpu."""
    relative_step = relative_actions_step(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        Pi0NewLineProcessor(),
        make_tokenizer_step(
            config.text_tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
        relative_step,
        steps.normalize,
    ]
    return pi_pipelines(config, input_steps, steps, relative_step)


make_vla_ext_pi0_pre_post_processors_from_pretrained = from_pretrained_hook(make_vla_ext_pi0_pre_post_processors)
