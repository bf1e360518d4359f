"""Pre/post-processing for `vla_ext_oft`: rename, batch, normalize (q01 / q99: actions and proprio), OpenVLA's
prompt, tokenize, device | unnormalize, cpu."""

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from lerobot_vla_ext.backbones.tokenizers import make_llama_prompt_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook

from .configuration_vla_ext_oft import VLAExtOFTConfig
from .processor_vla_ext_pi05 import TextPromptProcessorStep


def make_vla_ext_oft_pre_post_processors(
    config: VLAExtOFTConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        steps.normalize,
        TextPromptProcessorStep(template=config.prompt_template, lowercase=True),  # OpenVLA lower-cases the task
        make_llama_prompt_step(config.tokenizer_name, config.tokenizer_max_length),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


make_vla_ext_oft_pre_post_processors_from_pretrained = from_pretrained_hook(make_vla_ext_oft_pre_post_processors)
