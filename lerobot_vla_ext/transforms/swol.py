"""SWOL's processor steps: the observation at t + c for training batches (no-ops at inference).

- `SWOLSplitFutureStep`: LeRobot delivers every observation key as (B, 2, ...) when the policy asks for
  `observation_delta_indices = [0, c]`; the step keeps frame 0 under the key and moves frame 1 to
  "swol_future.<key>".
- `SWOLFuturePromptStep`: where the base puts state into the prompt (pi0.5's discretized state), builds and
  tokenizes the future observation's prompt into "swol_future.observation.language.{tokens,attention_mask}".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor

from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER, make_tokenizer_step
from lerobot_vla_ext.checks import check_choice
from lerobot_vla_ext.methods.swol import FUTURE


@ProcessorStepRegistry.register(name="lerobot_vla_ext_swol_split_future")
@dataclass
class SWOLSplitFutureStep(ProcessorStep):
    """Frame 0 of each two-frame observation stays under its key, frame 1 moves to "swol_future.<key>".

    `feature_ndims` maps observation keys to the number of dims of one frame (3 for images, 1 for state); a
    value with two more dims (batch, time) is split, anything else (inference) passes unchanged.
    """

    feature_ndims: dict[str, int] = field(default_factory=dict)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not observation:
            return transition
        new = dict(observation)
        for key, ndim in self.feature_ndims.items():
            value = observation.get(key)
            if isinstance(value, Tensor) and value.ndim == ndim + 2:
                if value.shape[1] != 2:
                    raise ValueError(f"`{key}` must hold 2 frames (t, t + c) along dim 1. Got {tuple(value.shape)}.")
                new[key], new[FUTURE + key] = value[:, 0], value[:, 1]
        transition = transition.copy()
        transition[TransitionKey.OBSERVATION] = new
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"feature_ndims": dict(self.feature_ndims)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # the future keys exist in training batches only


@ProcessorStepRegistry.register(name="lerobot_vla_ext_swol_future_prompt")
@dataclass
class SWOLFuturePromptStep(ProcessorStep):
    """Tokenize the prompt of the observation at t + c when it carries state (pi0.5's and pi0-FAST's discrete
    state).

    Runs LeRobot's prompt step of the base (`prompt_format`: "pi05" or "pi0_fast") and the base's tokenizer on
    a copy of the transition whose state is the future (normalized) state; placed before the base's own prompt
    step, so the task is still the raw task.
    """

    tokenizer_name: str = PALIGEMMA_TOKENIZER
    max_length: int = 200
    max_state_dim: int = 32
    prompt_format: str = "pi05"
    # As the base's own prompt: pi0-FAST's openpi style lower-cases the task and left-pads the prompt.
    lowercase_task: bool = False
    padding_side: str = "right"

    def __post_init__(self):
        from lerobot.policies.pi0_fast.processor_pi0_fast import Pi0FastPrepareStateAndLanguageTokenizerProcessorStep
        from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep

        prompts = {"pi05": Pi05PrepareStateTokenizerProcessorStep,
                   "pi0_fast": Pi0FastPrepareStateAndLanguageTokenizerProcessorStep}  # fmt: skip
        check_choice("prompt_format", self.prompt_format, prompts)
        self._prompt = prompts[self.prompt_format](max_state_dim=self.max_state_dim)
        check_choice("padding_side", self.padding_side, ("right", "left"))
        self._tokenize = make_tokenizer_step(
            self.tokenizer_name, max_length=self.max_length, padding_side=self.padding_side, padding="max_length"
        )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        if FUTURE + OBS_STATE not in observation:
            return transition
        future = transition.copy()
        future[TransitionKey.OBSERVATION] = {OBS_STATE: observation[FUTURE + OBS_STATE]}
        future[TransitionKey.COMPLEMENTARY_DATA] = data = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        if self.lowercase_task and isinstance(data.get("task"), list):
            data["task"] = [task.lower() for task in data["task"]]
        tokens = self._tokenize(self._prompt(future))[TransitionKey.OBSERVATION]
        transition = transition.copy()
        transition[TransitionKey.OBSERVATION] = {
            **observation,
            FUTURE + OBS_LANGUAGE_TOKENS: tokens[OBS_LANGUAGE_TOKENS],
            FUTURE + OBS_LANGUAGE_ATTENTION_MASK: tokens[OBS_LANGUAGE_ATTENTION_MASK],
        }
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "tokenizer_name": self.tokenizer_name,
            "max_length": self.max_length,
            "lowercase_task": self.lowercase_task,
            "padding_side": self.padding_side,
            "max_state_dim": self.max_state_dim,
            "prompt_format": self.prompt_format,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
