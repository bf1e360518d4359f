"""GF-VLA vs PI05: training-step time and action-chunk latency, as ratios measured side by side in one run.

Both policies are built from the same config sizes and hold the same PI05 weights (GF-VLA adds GateFlow, E
made non-zero so the enhancement is really computed). Measured on this machine, per size preset:

1. training step: forward + backward + AdamW step on one batch (lerobot-train's update without data loading);
2. `predict_action_chunk` (what `select_action` runs once per `n_action_steps` env steps): PI05; GF-VLA with
   no refinement; GF-VLA with N = 2 refinements reusing the key/value cache below the gate (the default);
   GF-VLA with N = 2 recomputing the whole prefix per refinement (`refinement_kv_reuse=false`); and with KV
   reuse and each refinement started from the previous prediction re-noised to t = 0.5 / 0.2
   (`refinement_start_time`: 5 / 2 of the 10 Euler steps per refinement; not the paper's computation).

Tiny presets are dominated by the action expert's Euler steps, which every refinement repeats; pi0.5 at its
real size is dominated by the 2B-parameter prefix. The report therefore adds an analytic estimate for the
paper's sizes from exact parameter counts (built on the meta device): matmul FLOPs 2 x params x tokens,
attention scores ignored.

    python benchmarks/gf_vla_speed.py --output benchmarks/results/gf_vla_speed.md
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot_policy_vla_ext  # noqa: E402, F401  (registers the types)
import torch  # noqa: E402
from _common import interleaved, machine_line, publish, ratio_cell, rounds_table, value_cell  # noqa: E402
from _pi import COMMON, PRESETS, chunk_seconds, features, make_batch, train_step_seconds  # noqa: E402
from lerobot.policies.factory import make_policy_config  # noqa: E402
from torch import nn  # noqa: E402

TRANSPORT_DIM = {"gemma_tiny": 32, "gemma_small": 64}  # half the VLM width


def make_policies(preset: dict):
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy

    size = preset["image_resolution"][0]
    torch.manual_seed(0)
    base = VLAExtPI05Policy(make_policy_config("vla_ext_pi05", **preset, **COMMON, **features(size)))
    transport = TRANSPORT_DIM[preset["paligemma_size"]]
    gf = GFVLAPolicy(make_policy_config("gf_vla", **preset, **COMMON, **features(size), transport_dim=transport))
    gf.load_state_dict(base.state_dict(), strict=False)
    gf.model.train_steps.fill_(10_000)
    nn.init.normal_(gf.model.gateflow.enhance[-1].weight, std=0.02)
    return base, gf


def paper_scale_estimate(refinements: int = 2) -> dict[str, float]:
    """Matmul FLOPs per chunk prediction / training step at gemma_2b + gemma_300m + so400m, 2 cameras."""
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPytorch

    config = make_policy_config("gf_vla", device="cpu", dtype=torch.float32, **features(224))
    with torch.device("meta"):
        model = GFVLAPytorch(config)
    pwe = model.paligemma_with_expert
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    vision = count(pwe.paligemma.model.vision_tower) + count(pwe.paligemma.model.multi_modal_projector)
    vlm_layers = count(pwe.paligemma.model.language_model.layers)
    expert_layers = count(pwe.gemma_expert.model.layers)
    image_tokens, text_tokens, chunk, steps = 2 * 256, config.tokenizer_max_length, config.chunk_size, 10
    prefix_tokens = image_tokens + text_tokens
    depth = config.vlm_gemma.depth
    upper = (depth - config.resolved_gate_layer) / depth  # share of the VLM layers from the gate up
    vision_flops = 2 * vision * 256 * 2
    prefix_flops = 2 * vlm_layers * prefix_tokens
    expert_flops = 2 * expert_layers * chunk * steps
    gateflow_flops = 2 * count(model.gateflow) * prefix_tokens
    base = vision_flops + prefix_flops + expert_flops
    reuse = base + refinements * (upper * prefix_flops + gateflow_flops + expert_flops)
    full = base + refinements * (prefix_flops + gateflow_flops + expert_flops)
    train_base = 3 * (vision_flops + prefix_flops + 2 * expert_layers * chunk)  # fwd + bwd, one flow step
    return {
        "chunk, N = 2, KV reuse": reuse / base,
        "chunk, N = 2, full prefix": full / base,
        "training step": (train_base + 3 * gateflow_flops) / train_base,
    }


FROM_NOISE = {"refinement_start_time": 1.0}  # the paper's refinement (every case sets it: options persist)
CHUNK_CASES = {
    "PI05": ("base", {}),
    "GF-VLA, no refinement": ("gf", {"refinement_iterations": 0, **FROM_NOISE}),
    "GF-VLA, N = 2, KV reuse": ("gf", {"refinement_iterations": 2, "refinement_kv_reuse": True, **FROM_NOISE}),
    "GF-VLA, N = 2, full prefix": ("gf", {"refinement_iterations": 2, "refinement_kv_reuse": False, **FROM_NOISE}),
    "GF-VLA, N = 2, KV reuse, refinements from t = 0.5": (
        "gf", {"refinement_iterations": 2, "refinement_kv_reuse": True, "refinement_start_time": 0.5}),
    "GF-VLA, N = 2, KV reuse, refinements from t = 0.2": (
        "gf", {"refinement_iterations": 2, "refinement_kv_reuse": True, "refinement_start_time": 0.2}),
}  # fmt: skip


def measure_preset(preset: dict, args) -> tuple[dict, dict, int]:
    """Every round's seconds per training step and per chunk for each case; the base's parameter count."""
    base, gf = make_policies(preset)
    policies = {"base": base, "gf": gf, "PI05": base, "GF-VLA": gf}
    batch = make_batch(args.batch_size, preset["image_resolution"][0])
    optimizers = {name: torch.optim.AdamW(policies[name].parameters(), lr=1e-5) for name in ("PI05", "GF-VLA")}
    train = interleaved(
        {name: name for name in optimizers},
        lambda name: train_step_seconds(policies[name], optimizers[name], batch, args.train_steps),
        args.rounds,
    )
    chunk = interleaved(
        CHUNK_CASES,
        lambda case: chunk_seconds(policies[case[0]], case[1], batch, args.chunk_calls),
        args.rounds,
    )
    return train, chunk, sum(p.numel() for p in base.parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=10)
    parser.add_argument("--chunk-calls", type=int, default=5)
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(max(1, os.cpu_count() or 1))

    lines = ["# GF-VLA vs PI05 speed", "", "", ""]  # the machine line once measured
    for preset_name in args.presets:
        preset = PRESETS[preset_name]
        train, chunk, params = measure_preset(preset, args)
        lines += [
            f"## Preset `{preset_name}` ({preset['paligemma_size']} + {preset['action_expert_size']}, "
            f"{preset['vision_variant']}, {preset['image_resolution'][0]} px, {params / 1e6:.2f} M parameters; "
            f"batch {args.batch_size}, chunk 10, 10 Euler steps)",
            "",
            "| measurement | PI05 | GF-VLA | ratio GF-VLA / PI05 |",
            "|---|---:|---:|---:|",
            f"| training step | {value_cell(train['PI05'])} | {value_cell(train['GF-VLA'])} | "
            f"{ratio_cell(train['GF-VLA'], train['PI05'])} |",
        ]
        for name in list(chunk)[1:]:
            lines.append(
                f"| predict_action_chunk: {name} | {value_cell(chunk['PI05'])} | {value_cell(chunk[name])} | "
                f"{ratio_cell(chunk[name], chunk['PI05'])} |"
            )
        lines += ["", *rounds_table("Training step, every round", train),
                  *rounds_table("predict_action_chunk, every round", chunk)]  # fmt: skip
    estimate = paper_scale_estimate()
    lines += [
        "## Estimate at the paper's size (gemma_2b + gemma_300m + SigLIP so400m, 2 cameras, gate at the last layer)",
        "",
        "Matmul FLOPs from exact parameter counts, attention scores ignored; not a measurement.",
        "",
        "| ratio GF-VLA / PI05 | estimate |",
        "|---|---:|",
        *(f"| {name} | {value:.4f} |" for name, value in estimate.items()),
        "",
        "`select_action` runs `predict_action_chunk` once every `n_action_steps` calls (10 here) and pops the",
        "queue otherwise, so its amortized ratio equals the chunk ratio.",
    ]
    lines[2] = machine_line(args.rounds)
    publish(lines, args.output)


if __name__ == "__main__":
    main()
