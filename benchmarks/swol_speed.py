"""SWOL vs its base (pi0, pi0.5, pi0-FAST): training-step time and inference latency, as ratios side by side in
one run.

Both policies hold the same base weights; the SWOL type adds the predictor and, in training, the auxiliary
no-grad pass on the frame at t + c, which stops at the target layer. Measured per base and size preset:

1. training step: forward + backward + AdamW step on one batch (SWOL's batch carries the future frame);
2. `predict_action_chunk`: SWOL's inference is the base's (expected ratio 1.00).

The auxiliary pass costs the vision tower plus `swol_target_layer` of L VLM layers, forward only; the tiny
presets' layer counts are 2 (tiny) and 4 (small) with the target in the middle, as layer 9 of pi0's 18.

    python benchmarks/swol_speed.py --output benchmarks/results/swol_speed.md
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot_policy_vla_ext  # noqa: E402, F401  (registers the types)
import torch  # noqa: E402
from _common import interleaved, machine_line, publish  # noqa: E402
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
    common = {k: v for k, v in COMMON.items() if k not in ("tokenizer_name", "num_inference_steps")}
    return dict(**sizes, **common, text_tokenizer_name=BYTE_TOKENIZER_FAST, action_tokenizer_name=str(folder),
                max_action_tokens=FAST_TOKENS, max_decoding_steps=FAST_TOKENS)  # fmt: skip


def make_policies(base: str, preset: dict):
    size = preset["image_resolution"][0]
    options = dict(**(pi0fast_options(preset) if base == "pi0fast" else {**preset, **COMMON}), **features(size))
    target = gemma_config(preset["paligemma_size"]).depth // 2
    torch.manual_seed(0)
    plain = get_policy_class(f"vla_ext_{base}")(make_policy_config(f"vla_ext_{base}", **options))
    swol = get_policy_class(f"swol_{base}")(make_policy_config(f"swol_{base}", **options, swol_target_layer=target))
    swol.load_state_dict(plain.state_dict(), strict=False)
    return plain, swol, target


def measure(base: str, preset: dict, args) -> tuple[dict, dict, int]:
    plain, swol, target = make_policies(base, preset)
    policies = {"base": plain, "SWOL": swol}
    size = preset["image_resolution"][0]
    fast = base == "pi0fast"
    batches = {"base": make_batch(args.batch_size, size, fast=fast),
               "SWOL": make_batch(args.batch_size, size, future=True, fast=fast)}  # fmt: skip
    optimizers = {name: torch.optim.AdamW(policy.parameters(), lr=1e-5) for name, policy in policies.items()}
    train = interleaved(
        {name: name for name in policies},
        lambda name: train_step_seconds(policies[name], optimizers[name], batches[name], args.train_steps),
        args.rounds,
    )
    chunk = interleaved(
        {name: name for name in policies},
        lambda name: chunk_seconds(policies[name], {}, batches["base"], args.chunk_calls),
        args.rounds,
    )
    return train, chunk, target


def paper_scale_estimate() -> float:
    """Training-step ratio from matmul FLOPs at pi0's size (gemma_2b + gemma_300m + SigLIP so400m, 2 cameras,
    48 text tokens, chunk 10, target layer 9 of 18): base step = 3 x forward (forward + backward), SWOL adds
    the forward of the vision tower and 9 VLM layers on o_{t+c}, and the predictor (3 x its forward)."""
    from lerobot_policy_vla_ext.modeling_vla_ext_pi0 import VLAExtPI0Pytorch

    config = make_policy_config("swol_pi0", device="cpu", dtype="float32", chunk_size=10, n_action_steps=10)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--chunk-calls", type=int, default=10)
    parser.add_argument("--bases", nargs="+", default=["pi0", "pi05", "pi0fast"], choices=["pi0", "pi05", "pi0fast"])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()

    lines = [
        "# SWOL vs base speed",
        "",
        machine_line(args.rounds),
        "",
        f"Batch {args.batch_size}, chunk 10, 10 Euler steps (pi0-FAST: {FAST_TOKENS} action tokens, decoded greedily "
        f"up to {FAST_TOKENS} steps); one image (plus its t + c frame and prompt for SWOL).",
        "",
        "| base | preset | target layer / L | training step base | SWOL | ratio | chunk base | SWOL | ratio |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for base in args.bases:
        for name in args.presets:
            preset = PRESETS[name]
            train, chunk, target = measure(base, preset, args)
            depth = gemma_config(preset["paligemma_size"]).depth
            lines.append(
                f"| {base} | {name} | {target} / {depth} | {1e3 * train['base']:.1f} ms | {1e3 * train['SWOL']:.1f} ms"
                f" | {train['SWOL'] / train['base']:.3f} | {1e3 * chunk['base']:.1f} ms | {1e3 * chunk['SWOL']:.1f} ms"
                f" | {chunk['SWOL'] / chunk['base']:.3f} |"
            )
    lines += [
        "",
        f"Estimate at pi0's size (matmul FLOPs from exact parameter counts, not a measurement): training step "
        f"{paper_scale_estimate():.3f}x; inference 1.000x (the same computation).",
    ]
    publish(lines, args.output)


if __name__ == "__main__":
    main()
