"""Pre/post-processing for `vla_ext_oft`: rename, batch, normalize (q01 / q99: actions and proprio), clip to
[-1, 1] (OFT's), OpenVLA's prompt, tokenize, device | unnormalize, cpu."""

from dataclasses import dataclass, field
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
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_vla_ext.backbones.tokenizers import make_llama_prompt_step
from lerobot_vla_ext.checkpoints import from_pretrained_hook
from lerobot_vla_ext.checks import check_choice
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


@ProcessorStepRegistry.register(name="lerobot_vla_ext_oft_action_dims")
@dataclass
class OFTActionDimensionsStep(ProcessorStep):
    """What OFT's "bounds_q99" normalization does that LeRobot's QUANTILES normalizer, one mode for every dimension,
    does not (openvla-oft `prismatic/vla/datasets/rlds/utils/data_utils.py`, `normalize_action_and_proprio`).

    The action dimensions in `raw` (OFT's mask: the gripper) stay in the data's units. Dimensions whose q01 equals
    their q99 (the data holds them constant; LeRobot's normalizer maps them to -1) become 0.
    `direction="to_model"` runs right after LeRobot's normalizer: the raw dimensions are mapped back to the data's
    units and the constant ones set to 0, for the action and the state alike. `"from_model"` runs right after the
    unnormalizer: the raw dimensions, which the model predicts in the data's units, are mapped back from the
    unnormalizer's output.
    """

    raw: list[int] = field(default_factory=list)
    direction: str = "to_model"
    zero_constant: bool = True
    stats: dict[str, dict[str, Any]] | None = None  # {feature: {"q01", "q99"}}, the normalizer's; saved as state

    def __post_init__(self):
        check_choice("direction", self.direction, ("to_model", "from_model"))
        self._bounds = {key: (torch.as_tensor(value["q01"], dtype=torch.float32),
                              torch.as_tensor(value["q99"], dtype=torch.float32))
                        for key, value in (self.stats or {}).items() if "q01" in value and "q99" in value}  # fmt: skip
        self.stats = None  # the state carries them

    def _apply(self, key: str, values: Tensor, action: bool) -> Tensor:
        if key not in self._bounds:
            return values
        low, high = (bound.to(values.device, values.dtype) for bound in self._bounds[key])
        span = torch.where(high == low, torch.full_like(high, 1e-8), high - low)  # LeRobot's denominator (eps 1e-8)
        values = values.clone()
        raw = [dim % values.shape[-1] for dim in self.raw] if action else []
        if self.direction == "to_model":  # the normalizer's 2 (x - q01) / span - 1, undone for `raw`
            if raw:
                values[..., raw] = (values[..., raw] + 1) / 2 * span[raw] + low[raw]
            if self.zero_constant:
                values = torch.where(high == low, torch.zeros_like(values), values)
        elif raw:  # after the unnormalizer's (n + 1) / 2 * span + q01: the model's own values for `raw`
            values[..., raw] = 2 * (values[..., raw] - low[raw]) / span[raw] - 1
        return values

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        action = transition.get(TransitionKey.ACTION)
        if isinstance(action, torch.Tensor):
            transition[TransitionKey.ACTION] = self._apply(ACTION, action, action=True)
        observation = transition.get(TransitionKey.OBSERVATION)
        if self.direction == "to_model" and observation and isinstance(observation.get(OBS_STATE), torch.Tensor):
            transition[TransitionKey.OBSERVATION] = {**observation,
                                                     OBS_STATE: self._apply(OBS_STATE, observation[OBS_STATE], False)}
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"raw": list(self.raw), "direction": self.direction, "zero_constant": self.zero_constant}

    def state_dict(self) -> dict[str, Tensor]:
        return {f"{key}.{name}": bound for key, (low, high) in self._bounds.items()
                for name, bound in (("q01", low), ("q99", high))}  # fmt: skip

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        keys = {name.rsplit(".", 1)[0] for name in state}
        self._bounds = {key: (state[f"{key}.q01"].float(), state[f"{key}.q99"].float()) for key in keys}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def dimension_steps(config: VLAExtOFTConfig, dataset_stats, direction: str) -> list[ProcessorStep]:
    """OFT's per-dimension normalization details (`raw_action_dims`, `zero_constant_dims`), when the config asks."""
    if not config.raw_action_dims and not config.zero_constant_dims:
        return []
    stats = {key: dataset_stats[key] for key in (ACTION, OBS_STATE) if dataset_stats and key in dataset_stats}
    return [OFTActionDimensionsStep(raw=list(config.raw_action_dims), direction=direction,
                                    zero_constant=config.zero_constant_dims, stats=stats or None)]  # fmt: skip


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
        *dimension_steps(config, dataset_stats, "to_model"),
        *([ClipNormalizedProcessorStep()] if config.clip_normalized else []),
        TextPromptProcessorStep(template=config.prompt_template, lowercase=True),  # OpenVLA lower-cases the task
        make_llama_prompt_step(config.tokenizer_name, config.tokenizer_max_length),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, *dimension_steps(config, dataset_stats, "from_model"),
                                         steps.to_cpu]  # fmt: skip
    return make_policy_processor_pipelines(
        input_steps=with_render_check(config, input_steps), output_steps=output_steps
    )


make_vla_ext_oft_pre_post_processors_from_pretrained = from_pretrained_hook(make_vla_ext_oft_pre_post_processors)
