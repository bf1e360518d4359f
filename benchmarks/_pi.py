"""Shared pieces of the pi-family benchmarks: size presets, features, batches and the timed loops."""

from __future__ import annotations

import time

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER

PRESETS = {
    "tiny": dict(paligemma_size="gemma_tiny", action_expert_size="gemma_tiny_expert",
                 vision_variant="siglip_tiny", image_resolution=(32, 32)),
    "small": dict(paligemma_size="gemma_small", action_expert_size="gemma_small_expert",
                  vision_variant="siglip_small", image_resolution=(64, 64)),
}  # fmt: skip
COMMON = dict(text_tokenizer_name=BYTE_TOKENIZER, tokenizer_max_length=48, dtype=torch.float32, device="cpu",
              chunk_size=10, n_action_steps=10, num_inference_steps=10)  # fmt: skip
STATE, ACTION, TOKENS = 8, 7, 48
FAST_TOKENS = 48  # pi0-FAST's max_action_tokens here: "Action: " + ~30 FAST tokens + "|" + eos, padded
IMAGE = "observation.images.front"


def features(size: int, cameras: tuple[str, ...] = (IMAGE,)) -> dict:
    return dict(
        input_features={
            **{camera: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for camera in cameras},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
    )


def make_batch(
    batch_size: int,
    size: int,
    future: bool = False,
    fast: bool = False,
    cameras: tuple[str, ...] = (IMAGE,),
    tokens: int = TOKENS,
) -> dict:
    """A preprocessed training batch; `future` adds SWOL's frame at t + c (as its processor step leaves it),
    `fast` pi0-FAST's action tokens (40 real of FAST_TOKENS) and, with `future`, the future prompt."""
    batch = {
        **{camera: torch.rand(batch_size, 3, size, size) for camera in cameras},
        "observation.state": torch.rand(batch_size, STATE) * 2 - 1,
        "observation.language.tokens": torch.randint(4, 260, (batch_size, tokens)),
        "observation.language.attention_mask": torch.ones(batch_size, tokens, dtype=torch.bool),
        "action": torch.randn(batch_size, COMMON["chunk_size"], ACTION),
        "action_is_pad": torch.zeros(batch_size, COMMON["chunk_size"], dtype=torch.bool),
    }
    if future:
        for camera in cameras:
            batch["swol_future." + camera] = torch.rand(batch_size, 3, size, size)
        batch["swol_future.observation.state"] = torch.rand(batch_size, STATE) * 2 - 1
    if fast:
        batch["action.tokens"] = torch.randint(260, 1284, (batch_size, FAST_TOKENS))
        batch["action.token_mask"] = torch.arange(FAST_TOKENS).expand(batch_size, -1) < 40
        if future:
            for key in ("observation.language.tokens", "observation.language.attention_mask"):
                batch["swol_future." + key] = batch[key].clone()
    return batch


def train_step_seconds(policy, optimizer, batch: dict, steps: int) -> float:
    """Forward + backward + optimizer step, as lerobot-train's update (without data loading)."""
    policy.train()
    start = time.perf_counter()
    for _ in range(steps):
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    return (time.perf_counter() - start) / steps


def chunk_seconds(policy, options: dict, batch: dict, calls: int) -> float:
    """predict_action_chunk latency after setting `options` on the policy's config."""
    for name, value in options.items():
        setattr(policy.config, name, value)
    policy.eval()
    start = time.perf_counter()
    with torch.no_grad():
        for _ in range(calls):
            policy.predict_action_chunk(batch)
    return (time.perf_counter() - start) / calls
