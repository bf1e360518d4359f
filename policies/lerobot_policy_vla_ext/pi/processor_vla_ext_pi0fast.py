"""Pre/post-processing for `vla_ext_pi0fast`: LeRobot's pi0-FAST pipeline, step for step, with two tokenizer
steps that load without remote code: the text tokenizer step from `config.text_tokenizer_name` (our offline
byte tokenizer, or LeRobot's hub tokenizer) and `FASTActionTokenizerProcessorStep` (LeRobot's action tokenizer
step with our FAST tokenizer)."""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.pi0_fast.processor_pi0_fast import Pi0FastPrepareStateAndLanguageTokenizerProcessorStep
from lerobot.processor import (
    ActionTokenizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
)

from lerobot_vla_ext.backbones.fast_tokenizer import load_action_tokenizer
from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER, action_side_tokenizer, make_tokenizer_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook

from .configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .pi_processors import pi_pipelines, relative_actions_step


@ProcessorStepRegistry.register(name="lerobot_vla_ext_fast_action_tokenizer")
@dataclass
class FASTActionTokenizerProcessorStep(ActionTokenizerProcessorStep):
    """LeRobot's ActionTokenizerProcessorStep ("Action: " + FAST tokens written as text tokens + "|" + eos,
    padded to `max_action_tokens`, with its mask) with our FAST tokenizer (`action_tokenizer_name`: a folder
    or hub repo of `lerobot-vla-fast-tokenizer`) and the text tokenizer `paligemma_tokenizer_name` loaded as
    LeRobot loads PaliGemma's (no BOS, EOS appended), neither with remote code.

    The tokenizers load when the first action arrives (training), not when the pipeline is built: at
    inference there is no action, so a saved preprocessor evaluates anywhere, even where the tokenizer folder
    it was trained with does not exist (the checkpoint keeps its own copy in `action_tokenizer/`)."""

    trust_remote_code: bool = False
    paligemma_tokenizer_name: str = PALIGEMMA_TOKENIZER

    def __post_init__(self):
        self.action_tokenizer = self.action_tokenizer_input_object

    def load_artifacts(self) -> None:
        """Load both tokenizers now (lerobot_vla_ext.checkpoints reads a temporary pipeline's files so)."""
        if self.action_tokenizer is None:
            self.action_tokenizer = load_action_tokenizer(self.action_tokenizer_name)
        if self._paligemma_tokenizer is None:
            self._paligemma_tokenizer = action_side_tokenizer(self.paligemma_tokenizer_name)

    def _tokenize_action(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.load_artifacts()
        return super()._tokenize_action(action)

    def get_config(self) -> dict[str, Any]:
        return {**super().get_config(), "fast_skip_tokens": self.fast_skip_tokens,
                "paligemma_tokenizer_name": self.paligemma_tokenizer_name}  # fmt: skip

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """LeRobot 0.7's portable pipeline: the FAST tokenizer's files saved with it (`action_tokenizer/`, the
        folder the policy writes its own copy to as well), loaded first if no action has arrived yet."""
        self.load_artifacts()
        return super().save_artifacts(save_directory)


def make_vla_ext_pi0fast_pre_post_processors(
    config: VLAExtPI0FastConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's `make_pi0_fast_pre_post_processors` order: rename, batch, relative, normalize, state + prompt,
    tokenize, action tokens, device | unnormalize, absolute, cpu."""
    relative_step = relative_actions_step(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        relative_step,
        steps.normalize,
        Pi0FastPrepareStateAndLanguageTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        make_tokenizer_step(
            config.text_tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),  # fmt: skip
        FASTActionTokenizerProcessorStep(
            action_tokenizer_name=config.action_tokenizer_name,
            max_action_tokens=config.max_action_tokens,
            fast_skip_tokens=config.fast_skip_tokens,
            paligemma_tokenizer_name=config.text_tokenizer_name,
        ),
        steps.to_device,
    ]
    return pi_pipelines(config, input_steps, steps, relative_step)


make_vla_ext_pi0fast_pre_post_processors_from_pretrained = from_pretrained_hook(
    make_vla_ext_pi0fast_pre_post_processors
)
