"""SWOL: hidden-space world modeling (paper 001_ad14953ba7fa3688, Sec. 3.2, eq. 4; Tables 3, 8-11).

    Z^L_P   = perception (prefix) tokens at layer L of the VLM, current observation o_t (with gradient)
    Z^l_P'  = the same tokens at layer l for the observation o_{t+c}, c = chunk length (auxiliary pass,
              no_grad, run only up to layer l)
    L_SWOL  = 1/n sum_i || P_pred(Z^L_P,i) - sg(Z^l_P',i) ||^2        eq. 4, i over non-pad perception tokens
    loss    = L_base + w * L_SWOL                                       w = 1e-4 (Table 10), l = 9 (Table 8)

Layers follow `lerobot_vla_ext.vlm_layers`: layer l is the residual stream after block l (1-indexed), 0 the
embeddings, L the last block's output before the final norm; "layer 9 of 18" is the output of the 9th block.
Modes (Table 11): "swol" (input L, target l), "dwm" (input and target the first layer: world modeling that
never touches the degraded deep layers) and "dwmd" (input and target both the last layer).

P_pred is "a single-layer MLP" (appendix C.3: input and output width d): read as one hidden layer,
Linear(d, h) - GELU - Linear(h, d) with h = d; "linear" (one Linear) and "transformer" (one pre-norm
Transformer encoder layer over the tokens, Table 9) are the alternatives.

Processor steps (training only; no-ops on single-frame inference batches):
- `SWOLSplitFutureStep`: LeRobot delivers every observation key as (B, 2, ...) when the policy asks for
  `observation_delta_indices = [0, c]`; the step keeps frame 0 under the key and moves frame 1 to
  "swol_future.<key>".
- `SWOLFuturePromptStep`: where the base puts state into the prompt (pi0.5's discretized state), builds and
  tokenizes the future observation's prompt into "swol_future.observation.language.{tokens,attention_mask}".
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn

from lerobot_vla_ext.vlm_layers import stream_input_module

FUTURE = "swol_future."  # key prefix of the observation at t + c
MODES = ("swol", "dwm", "dwmd")
PREDICTORS = ("mlp", "linear", "transformer")
TOKEN_SETS = ("all", "image")


def resolve_layers(mode: str, input_layer: int, target_layer: int, depth: int) -> tuple[int, int]:
    """(input layer, target layer) of a mode; negative layers count from depth + 1 (-1 = L)."""
    if mode == "dwm":
        return 1, 1
    if mode == "dwmd":
        return depth, depth
    return input_layer % (depth + 1), target_layer % (depth + 1)


@contextmanager
def capture_stream(language_model: nn.Module, layer: int) -> Iterator[list[Tensor]]:
    """Record the prefix stream at `layer` (B, T_prefix, D) each time the VLM runs inside the block.

    A forward pre-hook on `stream_input_module`: it fires in the joint training pass and in prefix-only
    passes, and keeps the autograd graph (the captured tensor is the model's own).
    """
    captured: list[Tensor] = []
    handle = stream_input_module(language_model, layer).register_forward_pre_hook(
        lambda module, args: captured.append(args[0])
    )
    try:
        yield captured
    finally:
        handle.remove()


class Predictor(nn.Module):
    """P_pred: R^d -> R^d applied to each perception token (module docstring for the readings)."""

    def __init__(self, width: int, kind: str = "mlp", hidden_dim: int | None = None, num_heads: int = 8):
        super().__init__()
        if kind not in PREDICTORS:
            raise ValueError(f"`swol_predictor` must be one of {PREDICTORS}. Got {kind!r}.")
        self.kind = kind
        hidden = hidden_dim or width
        if kind == "mlp":
            self.net = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))
        elif kind == "linear":
            self.net = nn.Linear(width, width)
        else:
            self.net = nn.TransformerEncoderLayer(
                width, num_heads, dim_feedforward=hidden, dropout=0.0, batch_first=True, norm_first=True
            )

    def forward(self, tokens: Tensor, mask: Tensor | None = None) -> Tensor:
        """tokens (B, T, d), mask (B, T) True for real tokens -> (B, T, d)."""
        if self.kind == "transformer":
            return self.net(tokens, src_key_padding_mask=None if mask is None else ~mask)
        return self.net(tokens)


def swol_loss(prediction: Tensor, target: Tensor, token_mask: Tensor, sample_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Eq. 4 per sample and averaged.

    prediction, target (B, T, d); token_mask (B, T) tokens in the loss; sample_mask (B,) samples in the loss
    (the future frame exists). Returns per-sample losses (B,) (0 where left out) and their mean over the
    samples in the loss (0, still attached to the graph, when none is).
    """
    per_token = (prediction.float() - target.detach().float()).square().sum(-1)  # ||.||^2, (B, T); sg(target)
    mask = token_mask & sample_mask[:, None]
    count = mask.sum(-1)  # (B,)
    per_sample = (per_token * mask).sum(-1) / count.clamp_min(1)
    kept = count > 0
    mean = per_sample[kept].mean() if kept.any() else per_sample.sum() * 0.0
    return per_sample, mean


def split_future(batch: dict[str, Any]) -> dict[str, Any]:
    """The "swol_future." entries of a batch, without the prefix."""
    return {key[len(FUTURE) :]: value for key, value in batch.items() if key.startswith(FUTURE)}


def future_is_pad(batch: dict[str, Any], keys: list[str]) -> Tensor | None:
    """(B,) True where the frame at t + c is past the episode end, from LeRobot's `<key>_is_pad` (B, 2)."""
    flags = [batch[f"{key}_is_pad"][:, -1].bool() for key in keys if f"{key}_is_pad" in batch]
    return torch.stack(flags).any(0) if flags else None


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
    """Tokenize the prompt of the observation at t + c when it carries state (pi0.5's discrete state).

    Runs LeRobot's pi0.5 prompt step and the base's tokenizer on a copy of the transition whose state is the
    future (normalized) state; placed before the base's own prompt step, so the task is still the raw task.
    """

    tokenizer_name: str = "google/paligemma-3b-pt-224"
    max_length: int = 200
    max_state_dim: int = 32

    def __post_init__(self):
        from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep

        from lerobot_vla_ext.tiny import make_tokenizer_step

        self._prompt = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=self.max_state_dim)
        self._tokenize = make_tokenizer_step(
            self.tokenizer_name, max_length=self.max_length, padding_side="right", padding="max_length"
        )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        if FUTURE + OBS_STATE not in observation:
            return transition
        future = transition.copy()
        future[TransitionKey.OBSERVATION] = {OBS_STATE: observation[FUTURE + OBS_STATE]}
        future[TransitionKey.COMPLEMENTARY_DATA] = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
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
            "max_state_dim": self.max_state_dim,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
