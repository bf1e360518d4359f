"""Pre/post-processing for `vla_ext_pi0fast`: LeRobot's pi0-FAST pipeline, step for step, with two tokenizer
steps that load without remote code: the text tokenizer step from `config.text_tokenizer_name` (our offline
byte tokenizer, or LeRobot's hub tokenizer) and `FASTActionTokenizerProcessorStep` (LeRobot's action tokenizer
step with our FAST tokenizer)."""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi0_fast.processor_pi0_fast import Pi0FastPrepareStateAndLanguageTokenizerProcessorStep
from lerobot.processor import (
    ActionTokenizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
)
from lerobot.utils.constants import ACTION_TOKENS, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_vla_ext.backbones.fast_tokenizer import load_action_tokenizer
from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER, action_side_tokenizer, make_tokenizer_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook
from lerobot_vla_ext.methods.swol import FUTURE

from .configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .pi_processors import pi_pipelines, relative_actions_step


@ProcessorStepRegistry.register(name="lerobot_vla_ext_pi0fast_openpi_prompt")
@dataclass
class OpenPIPromptProcessorStep(Pi0FastPrepareStateAndLanguageTokenizerProcessorStep):
    """LeRobot's pi0-FAST prompt ("Task: <task>, State: <bins>;\\n") with the task lower-cased, as openpi writes it
    (`prompt_style="openpi"`, configuration_vla_ext_pi0fast.py)."""

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        tasks = data.get(self.task_key)
        if tasks is not None:
            transition = {**transition, TransitionKey.COMPLEMENTARY_DATA: {
                **data, self.task_key: [task.lower() for task in tasks] if isinstance(tasks, list) else tasks.lower()}}
        return super().__call__(transition)


def prompt_into_action_tokens(observation: dict, action_tokens, prefix: str = "") -> tuple[dict, Any]:
    """openpi's sequence from LeRobot's: the left-padded prompt's last token (its last column) replaces the BOS that
    heads the action tokens, so the next-token loss over the action tokens predicts "Action" from it."""
    tokens, mask = observation[prefix + OBS_LANGUAGE_TOKENS], observation[prefix + OBS_LANGUAGE_ATTENTION_MASK]
    shortened = {**observation, prefix + OBS_LANGUAGE_TOKENS: tokens[..., :-1],
                 prefix + OBS_LANGUAGE_ATTENTION_MASK: mask[..., :-1]}  # fmt: skip
    if action_tokens is None:
        return shortened, None
    return shortened, torch.cat([tokens[..., -1:], action_tokens[..., 1:]], dim=-1)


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
    prompt_style: str = "lerobot"  # "openpi": the prompt's last token heads the action tokens (`prompt_into_...`)

    def __post_init__(self):
        self.action_tokenizer = self.action_tokenizer_input_object

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = super().__call__(transition)
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if self.prompt_style != "openpi" or data.get(ACTION_TOKENS) is None:  # inference: the whole prompt is read
            return transition
        observation, action_tokens = prompt_into_action_tokens(transition[TransitionKey.OBSERVATION],
                                                               data[ACTION_TOKENS])  # fmt: skip
        if FUTURE + OBS_LANGUAGE_TOKENS in observation:  # SWOL's prompt at t + c: its perception tokens the same way
            observation, _ = prompt_into_action_tokens(observation, None, FUTURE)
        return {**transition, TransitionKey.OBSERVATION: observation,
                TransitionKey.COMPLEMENTARY_DATA: {**data, ACTION_TOKENS: action_tokens}}  # fmt: skip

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
        return {**super().get_config(), "fast_skip_tokens": self.fast_skip_tokens, "prompt_style": self.prompt_style,
                "paligemma_tokenizer_name": self.paligemma_tokenizer_name}  # fmt: skip

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """LeRobot 0.7's portable pipeline: the FAST tokenizer's files saved with it (`action_tokenizer/`, the
        folder the policy writes its own copy to as well), loaded first if no action has arrived yet."""
        self.load_artifacts()
        return super().save_artifacts(save_directory)


def prompt_step(config: VLAExtPI0FastConfig) -> ProcessorStep:
    """The prompt step of `config.prompt_style`: LeRobot's, or openpi's (the task lower-cased)."""
    if config.prompt_style == "openpi":
        return OpenPIPromptProcessorStep(max_state_dim=config.max_state_dim)
    return Pi0FastPrepareStateAndLanguageTokenizerProcessorStep(max_state_dim=config.max_state_dim)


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
        prompt_step(config),
        make_tokenizer_step(
            config.text_tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="left" if config.prompt_style == "openpi" else "right",
            padding="max_length",
        ),  # fmt: skip
        FASTActionTokenizerProcessorStep(
            action_tokenizer_name=config.action_tokenizer_name,
            max_action_tokens=config.max_action_tokens,
            fast_skip_tokens=config.fast_skip_tokens,
            paligemma_tokenizer_name=config.text_tokenizer_name,
            prompt_style=config.prompt_style,
        ),
        steps.to_device,
    ]
    return pi_pipelines(config, input_steps, steps, relative_step)


make_vla_ext_pi0fast_pre_post_processors_from_pretrained = from_pretrained_hook(
    make_vla_ext_pi0fast_pre_post_processors
)
