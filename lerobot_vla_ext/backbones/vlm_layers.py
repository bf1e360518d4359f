"""Prefix-only passes through the PaliGemma language model of pi0 / pi0.5 by layer range.

Layer convention (used by GF-VLA's `gate_layer` and SWOL's layers): layer l in 0..L names the prefix residual
stream entering block l + 1, i.e. the output of block l (1-indexed); 0 is the token embeddings, L (the depth)
the last block's output before the final norm. transformers' `hidden_states[l]` is the same tensor for
l < L (its last entry is taken after the final norm).
"""

from __future__ import annotations

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from torch import Tensor, nn


def prefix_attention(pad_masks: Tensor, att_masks: Tensor) -> tuple[Tensor, Tensor]:
    """4-D additive attention mask and position ids of a prefix, as pi0 / pi0.5 build them for inference."""
    mask_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
    return mask_4d, torch.cumsum(pad_masks, dim=1) - 1


def run_vlm_layers(
    language_model: nn.Module,
    hidden: Tensor,
    start: int,
    stop: int,
    attention_mask: Tensor,
    position_ids: Tensor,
    cache=None,
) -> Tensor:
    """Run blocks start + 1 .. stop (`language_model.layers[start:stop]`) on the prefix stream at layer `start`.

    The calls PiGemmaModel.forward makes for each layer (same mask, rotary embedding and cache positions, eager
    attention as LeRobot sets it for prefix passes), restricted to a range; with a `cache` (DynamicCache) the
    layers' keys/values are stored in it. Returns the stream at layer `stop`.
    """
    language_model.config._attn_implementation = "eager"  # noqa: SLF001  (as LeRobot's sample_actions)
    if language_model.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
        hidden = hidden.to(torch.bfloat16)
    position_embeddings = language_model.rotary_emb(hidden, position_ids)
    cache_position = torch.arange(hidden.shape[1], device=hidden.device)
    for layer in language_model.layers[start:stop]:
        hidden = layer(
            hidden,
            attention_mask=attention_mask,
            position_ids=position_ids,
            past_key_values=cache,
            use_cache=cache is not None,
            cache_position=cache_position,
            position_embeddings=position_embeddings,
        )
    return hidden


def stream_input_module(language_model: nn.Module, layer: int) -> nn.Module:
    """The module whose forward input is the prefix stream at `layer` (see the convention above): block
    layer + 1's input norm, or the final norm for layer = L. Its forward pre-hook sees that stream in the
    prefix-only pass and in pi0's joint prefix + suffix training pass alike."""
    depth = len(language_model.layers)
    if not 0 <= layer <= depth:
        raise ValueError(f"`layer` must be in [0, {depth}]. Got {layer}.")
    return language_model.norm if layer == depth else language_model.layers[layer].input_layernorm
