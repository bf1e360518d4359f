"""SWOL vs its base (pi0, pi0.5, pi0-FAST, OFT): training-step time and inference latency, as ratios side by side in
one run.

Both policies hold the same base weights; the SWOL type adds the predictor and, in training, the auxiliary
no-grad pass on the frame at t + c, which stops at the target layer. Measured per base and size preset:

1. training step: forward + backward + AdamW step on one batch (SWOL's batch carries the future frame);
2. `predict_action_chunk`: SWOL's inference is the base's (expected ratio 1.00).

The auxiliary pass costs the vision tower plus `swol_target_layer` of L VLM layers, forward only; the tiny
presets' layer counts are 2 (tiny) and 4 (small) with the target in the middle, as layer 9 of pi0's 18.
OFT (`vla_ext_oft`) uses MVP's tiny towers (DINOv2 + SigLIP, one layer each) with llama_mini (tiny, 32 px) or
llama_small (small, 64 px), LoRA rank 4 on them, and its auxiliary pass runs the whole parallel-decoding
sequence (perception tokens and the 70 empty action slots) up to the target layer.

    python benchmarks/swol_speed.py --output benchmarks/results/swol_speed.md
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot_policy_vla_ext  # noqa: E402, F401  (registers the types)
import torch  # noqa: E402
from _common import interleaved, machine_line, publish, ratio_cell, rounds_table, value_cell  # noqa: E402
from _pi import ACTION, COMMON, FAST_TOKENS, PRESETS, chunk_seconds, features, make_batch, train_step_seconds  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_policy_config  # noqa: E402

from lerobot_vla_ext.backbones.pi_sizes import gemma_config  # noqa: E402
from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER_FAST  # noqa: E402


def pi0fast_options(preset: dict) -> dict:
    """vla_ext_pi0fast's sizes for a preset (no action expert) with a FAST tokenizer fitted on smooth chunks."""
    import tempfile

    import numpy as np

    from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer

    t = np.linspace(0, 1, COMMON["chunk_size"])[None, :, None]
    phases = np.random.default_rng(0).uniform(0, 1, (200, 1, ACTION))
    fitted = FASTActionTokenizer.fit(np.sin(2 * np.pi * (t * 0.5 + phases)), normalization="QUANTILES")
    folder = fitted.save_pretrained(Path(tempfile.mkdtemp()) / "fast")
    sizes = {k: v for k, v in preset.items() if k != "action_expert_size"}
    common = {k: v for k, v in COMMON.items() if k not in ("text_tokenizer_name", "num_inference_steps")}
    return dict(**sizes, **common, text_tokenizer_name=BYTE_TOKENIZER_FAST, action_tokenizer_name=str(folder),
                max_action_tokens=FAST_TOKENS, max_decoding_steps=FAST_TOKENS)  # fmt: skip


OFT_LMS = {"tiny": "llama_mini", "small": "llama_small"}


def oft_options(name: str) -> dict:
    return dict(vision_backbones=("dinov2_tiny", "siglip_vision_tiny"), language_model=OFT_LMS[name],
                tokenizer_name=COMMON["text_tokenizer_name"], tokenizer_max_length=COMMON["tokenizer_max_length"],
                vision_image_size=PRESETS[name]["image_resolution"][0], vision_feature_layer=-1, lora_rank=4,
                chunk_size=COMMON["chunk_size"], n_action_steps=COMMON["chunk_size"], device="cpu")  # fmt: skip


def depth(base: str, name: str) -> int:
    if base == "oft":
        from lerobot_vla_ext.backbones.mvp_encoders import LM_PRESETS

        return LM_PRESETS[OFT_LMS[name]]["num_hidden_layers"]
    return gemma_config(PRESETS[name]["paligemma_size"]).depth


def make_policies(base: str, name: str):
    preset = PRESETS[name]
    size = preset["image_resolution"][0]
    if base == "oft":
        options = dict(**oft_options(name), **features(size))
    else:
        options = dict(**(pi0fast_options(preset) if base == "pi0fast" else {**preset, **COMMON}), **features(size))
    target = depth(base, name) // 2
    torch.manual_seed(0)
    plain = get_policy_class(f"vla_ext_{base}")(make_policy_config(f"vla_ext_{base}", **options))
    swol = get_policy_class(f"swol_{base}")(make_policy_config(f"swol_{base}", **options, swol_target_layer=target))
    swol.load_state_dict(plain.state_dict(), strict=False)
    return plain, swol, target


def measure(base: str, name: str, args) -> tuple[dict, dict, int]:
    plain, swol, target = make_policies(base, name)
    policies = {"base": plain, "SWOL": swol}
    size = PRESETS[name]["image_resolution"][0]
    fast = base == "pi0fast"
    batches = {"base": make_batch(args.batch_size, size, fast=fast),
               "SWOL": make_batch(args.batch_size, size, future=True, fast=fast)}  # fmt: skip
    optimizers = {key: torch.optim.AdamW(policy.get_optim_params(), lr=1e-5) for key, policy in policies.items()}
    train = interleaved(
        {key: key for key in policies},
        lambda key: train_step_seconds(policies[key], optimizers[key], batches[key], args.train_steps),
        args.rounds,
    )
    chunk = interleaved(
        {key: key for key in policies},
        lambda key: chunk_seconds(policies[key], {}, batches["base"], args.chunk_calls),
        args.rounds,
    )
    return train, chunk, target


def paper_scale_estimate() -> float:
    """Training-step ratio from matmul FLOPs at pi0's size (gemma_2b + gemma_300m + SigLIP so400m, 2 cameras,
    48 text tokens, chunk 10, target layer 9 of 18): base step = 3 x forward (forward + backward), SWOL adds
    the forward of the vision tower and 9 VLM layers on o_{t+c}, and the predictor (3 x its forward)."""
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi0 import VLAExtPI0Pytorch

    config = make_policy_config("swol_pi0", device="cpu", dtype=torch.float32, chunk_size=10, n_action_steps=10)
    with torch.device("meta"):
        model = VLAExtPI0Pytorch(config)
    pwe = model.paligemma_with_expert
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    image_tokens, text_tokens = 2 * 256, 48
    vision = 2 * (count(pwe.paligemma.model.vision_tower) + count(pwe.paligemma.model.multi_modal_projector)) * 256 * 2
    vlm = 2 * count(pwe.paligemma.model.language_model.layers) * (image_tokens + text_tokens)
    expert = 2 * count(pwe.gemma_expert.model.layers) * config.chunk_size
    width = config.vlm_gemma.width
    predictor = 2 * (2 * width * width) * (image_tokens + text_tokens)
    input_layer, target_layer = config.swol_layers
    base = 3 * (vision + vlm + expert)
    return (base + vision + target_layer / input_layer * vlm + 3 * predictor) / base


def oft_paper_scale_estimate(lora: bool = True) -> float:
    """Training-step ratio from matmul FLOPs at OpenVLA-OFT's size (DINOv2-L/14 with registers + SigLIP so400m/14
    at 224 px, Llama-2 7B; SWOL's Table 6 on CALVIN: 2 cameras of 256 patches, about 30 prompt tokens, chunk 10 x
    7-D = 70 action slots, target layer 9 of 32). With LoRA the frozen weights take no weight gradients: the
    base step is about 2 x forward (3 x with full fine-tuning); SWOL adds the forward of both towers and of 9 LM
    layers over the whole sequence at t + c, and the predictor (d = 4096, trained: 3 x its forward) over the
    perception tokens."""
    from transformers import AutoModel, Dinov2WithRegistersConfig, LlamaConfig, SiglipVisionConfig

    configs = [Dinov2WithRegistersConfig(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16,
                                         intermediate_size=4096, patch_size=14, image_size=224),
               SiglipVisionConfig(hidden_size=1152, num_hidden_layers=27, num_attention_heads=16,
                                  intermediate_size=4304, patch_size=14, image_size=224)]  # fmt: skip
    llama = LlamaConfig(hidden_size=4096, num_hidden_layers=32, num_attention_heads=32, intermediate_size=11008)
    with torch.device("meta"):
        towers = sum(sum(p.numel() for p in AutoModel.from_config(c).parameters()) for c in configs)
        layers = sum(p.numel() for p in AutoModel.from_config(llama).layers.parameters())
    patches, prompt, slots, target = 2 * 256, 30, 70, 9
    vision = 2 * towers * patches  # each camera through both towers
    lm = 2 * layers * (patches + prompt + slots)
    width = llama.hidden_size
    predictor = 3 * 2 * (2 * width * width) * (patches + prompt)
    base = (2 if lora else 3) * (vision + lm)
    return (base + vision + target / llama.num_hidden_layers * lm + predictor) / base


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--chunk-calls", type=int, default=10)
    parser.add_argument(
        "--bases", nargs="+", default=["pi0", "pi05", "pi0fast", "oft"], choices=["pi0", "pi05", "pi0fast", "oft"]
    )
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()

    lines = [
        "# SWOL vs base speed",
        "",
        "",  # the machine line once measured
        "",
        f"Batch {args.batch_size}, chunk 10, 10 Euler steps (pi0-FAST: {FAST_TOKENS} action tokens, decoded greedily "
        f"up to {FAST_TOKENS} steps); one image (plus its t + c frame and prompt for SWOL).",
        "",
        "| base | preset | target layer / L | training step base | SWOL | ratio | chunk base | SWOL | ratio |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    every_round = []
    for base in args.bases:
        for name in args.presets:
            train, chunk, target = measure(base, name, args)
            lines.append(
                f"| {base} | {name} | {target} / {depth(base, name)} | {value_cell(train['base'])}"
                f" | {value_cell(train['SWOL'])} | {ratio_cell(train['SWOL'], train['base'])}"
                f" | {value_cell(chunk['base'])} | {value_cell(chunk['SWOL'])}"
                f" | {ratio_cell(chunk['SWOL'], chunk['base'])} |"
            )
            every_round += rounds_table(
                f"{base}, {name}, every round",
                {f"{part} {key}": values for part, rounds in (("training step", train), ("chunk", chunk))
                 for key, values in rounds.items()},
            )  # fmt: skip
    lines += [
        "",
        *every_round,
        f"Estimate at pi0's size (matmul FLOPs from exact parameter counts, not a measurement): training step "
        f"{paper_scale_estimate():.3f}x; inference 1.000x (the same computation).",
    ]
    if "oft" in args.bases:
        lines.append(
            f"Estimate at OpenVLA-OFT's size (the same way): training step {oft_paper_scale_estimate():.3f}x "
            f"with LoRA, {oft_paper_scale_estimate(lora=False):.3f}x with full fine-tuning."
        )
    lines[2] = machine_line(args.rounds)
    publish(lines, args.output)


if __name__ == "__main__":
    main()
