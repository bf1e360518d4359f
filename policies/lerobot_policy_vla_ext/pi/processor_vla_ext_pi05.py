"""Pre/post-processing for `vla_ext_pi05` (and its subclasses): LeRobot's PI05 pipeline, step for step.

Two differences, both from config fields: the tokenizer step is built from `config.text_tokenizer_name` (our
offline byte tokenizer, or LeRobot's hub tokenizer), and `discrete_state_input=False` writes openpi's
state-free prompt.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
)

from lerobot_vla_ext.backbones.tokenizers import make_tokenizer_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook

from .configuration_vla_ext_pi05 import VLAExtPI05Config
from .pi_processors import pi_pipelines, relative_actions_step


@ProcessorStepRegistry.register(name="lerobot_vla_ext_text_prompt")
@dataclass
class TextPromptProcessorStep(ProcessorStep):
    """The cleaned task text (underscores and newlines to spaces) written into `template`: openpi's prompt without
    discrete state by default (the task followed by "\\n"); OpenVLA's for `vla_ext_oft` (lower-cased)."""

    task_key: str = "task"
    template: str = "{task}\n"
    lowercase: bool = False

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        tasks = transition.get(TransitionKey.COMPLEMENTARY_DATA, {}).get(self.task_key)
        if tasks is None:
            raise ValueError(f"No `{self.task_key}` in the transition's complementary data.")
        tasks = [tasks] if isinstance(tasks, str) else tasks
        transition = transition.copy()
        transition[TransitionKey.COMPLEMENTARY_DATA] = {
            **transition[TransitionKey.COMPLEMENTARY_DATA],
            self.task_key: [self.template.replace("{task}", self._clean(task)) for task in tasks],
        }
        return transition

    def _clean(self, task: str) -> str:
        task = task.strip().replace("_", " ").replace("\n", " ")
        return task.lower() if self.lowercase else task

    def get_config(self) -> dict[str, Any]:
        return {"task_key": self.task_key, "template": self.template, "lowercase": self.lowercase}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_vla_ext_pi05_pre_post_processors(
    config: VLAExtPI05Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's `make_pi05_pre_post_processors` order: rename, batch, relative, normalize, prompt, tokenize,
    device | unnormalize, absolute, cpu."""
    relative_step = relative_actions_step(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    prompt_step = (
        Pi05PrepareStateTokenizerProcessorStep(  # needs the normalized state
            max_state_dim=config.max_state_dim,
            include_state_in_prompt=not config.use_proprioceptive_memory,  # as LeRobot 0.7: MEM projects it instead
        )
        if config.discrete_state_input
        else TextPromptProcessorStep()
    )
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        relative_step,
        steps.normalize,
        prompt_step,
        make_tokenizer_step(
            config.text_tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
    ]
    return pi_pipelines(config, input_steps, steps, relative_step)


make_vla_ext_pi05_pre_post_processors_from_pretrained = from_pretrained_hook(make_vla_ext_pi05_pre_post_processors)
