"""SWOL: hidden-space world modeling (paper: OpenReview qR2TjMZ10B, Sec. 3.2, eq. 4; Tables 3, 8-11).

    Z^L_P   = perception (prefix) tokens at layer L of the VLM, current observation o_t (with gradient)
    Z^l_P'  = the same tokens at layer l for the observation o_{t+c}, c = chunk length (auxiliary pass,
              no_grad, run only up to layer l)
    L_SWOL  = 1/n sum_i || P_pred(Z^L_P,i) - sg(Z^l_P',i) ||^2        eq. 4, i over non-pad perception tokens
    loss    = L_base + w * L_SWOL                                       w = 1e-4 (Table 10), l = 9 (Table 8)

Layers follow `lerobot_vla_ext.backbones.vlm_layers`: layer l is the residual stream after block l (1-indexed), 0 the
embeddings, L the last block's output before the final norm; "layer 9 of 18" is the output of the 9th block.
Modes (Table 11): "swol" (input L, target l), "dwm" (input the first layer, so the loss never reaches the
degraded deep layers; the paper fixes only that input: the target is SWOL's l by default, or layer 1 with
`dwm_target="input"`) and "dwmd" (input and target both the last layer).

P_pred is "a single-layer MLP" (appendix C.3: input and output width d): read as one hidden layer,
Linear(d, h) - GELU - Linear(h, d) with h = d; "linear" (one Linear) and "transformer" (one pre-norm
Transformer encoder layer over the tokens, Table 9) are the alternatives.

The processor steps that deliver the observation at t + c are in `lerobot_vla_ext.transforms.swol`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from lerobot_vla_ext.backbones.vlm_layers import stream_input_module

FUTURE = "swol_future."  # key prefix of the observation at t + c
MODES = ("swol", "dwm", "dwmd")
DWM_TARGETS = ("swol", "input")
PREDICTORS = ("mlp", "linear", "transformer")
TOKEN_SETS = ("all", "image")


def resolve_layers(
    mode: str, input_layer: int, target_layer: int, depth: int, dwm_target: str = "swol"
) -> tuple[int, int]:
    """(input layer, target layer) of a mode; negative layers count from depth + 1 (-1 = L)."""
    if mode == "dwm":
        return 1, (1 if dwm_target == "input" else target_layer % (depth + 1))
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
