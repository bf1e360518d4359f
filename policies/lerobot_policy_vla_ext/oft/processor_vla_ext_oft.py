"""Pre/post-processing for `vla_ext_oft`: rename, batch, normalize (q01 / q99: actions and proprio), clip to
[-1, 1] (OFT's), OpenVLA's prompt, tokenize, device | unnormalize, cpu."""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_vla_ext.backbones.tokenizers import make_llama_prompt_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook
from lerobot_vla_ext.envs.render import with_render_check

from ..pi.processor_vla_ext_pi05 import TextPromptProcessorStep
from .configuration_vla_ext_oft import VLAExtOFTConfig


@ProcessorStepRegistry.register(name="lerobot_vla_ext_clip_normalized")
@dataclass
class ClipNormalizedProcessorStep(ProcessorStep):
    """Clamp the normalized action and state to [-1, 1], as OFT's "bounds_q99" normalization does (values beyond
    the dataset's 1st / 99th percentiles become -1 / 1; LeRobot's QUANTILES normalizer maps them there without
    clipping). Runs right after the normalizer; the action's unnormalization is unchanged."""

    low: float = -1.0
    high: float = 1.0

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        action = transition.get(TransitionKey.ACTION)
        if isinstance(action, torch.Tensor):
            transition[TransitionKey.ACTION] = action.clamp(self.low, self.high)
        observation = transition.get(TransitionKey.OBSERVATION)
        if observation and isinstance(observation.get(OBS_STATE), torch.Tensor):
            observation = {**observation, OBS_STATE: observation[OBS_STATE].clamp(self.low, self.high)}
            transition[TransitionKey.OBSERVATION] = observation
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"low": self.low, "high": self.high}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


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
        *([ClipNormalizedProcessorStep()] if config.clip_normalized else []),
        TextPromptProcessorStep(template=config.prompt_template, lowercase=True),  # OpenVLA lower-cases the task
        make_llama_prompt_step(config.tokenizer_name, config.tokenizer_max_length),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(
        input_steps=with_render_check(config, input_steps), output_steps=output_steps
    )


make_vla_ext_oft_pre_post_processors_from_pretrained = from_pretrained_hook(make_vla_ext_oft_pre_post_processors)
