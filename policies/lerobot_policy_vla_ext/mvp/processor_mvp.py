"""Pre/post-processing for `mvp`: rename, batch, SO(3) feedback-learning augmentation (training batches only),
normalize (actions q01/q99), tokenize the task, device | unnormalize, cpu."""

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
from lerobot_vla_ext.envs.render import with_render_check
from lerobot_vla_ext.transforms.so3_augmentation import SO3AugmentationStep

from .configuration_mvp import MVPConfig


def make_mvp_pre_post_processors(
    config: MVPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The SO(3) step rotates every action of a training sample (its K past actions and its chunk, one R per
    sample) in physical units, before normalization; it never acts at inference (no action in the batch).

    The normalizer holds the dataset's own action stats, as LeRobot's does (and as lerobot-train puts back
    when it fine-tunes from a checkpoint); the rotation-covering range that keeps rotated actions in [-1, 1]
    is an affine map inside the model (`MVPModel.to_covering`, from the same stats).
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        SO3AugmentationStep(
            enabled=config.so3_mode != "off",
            mode=config.so3_mode,
            max_angle_deg=config.so3_max_angle_deg,
            action_layout=config.action_layout,
            seed=config.so3_seed,
        ),
        steps.normalize,
        make_llama_prompt_step(config.tokenizer_name, config.tokenizer_max_length),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(
        input_steps=with_render_check(config, input_steps), output_steps=output_steps
    )


make_mvp_pre_post_processors_from_pretrained = from_pretrained_hook(make_mvp_pre_post_processors)
