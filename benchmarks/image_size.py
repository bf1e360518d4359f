"""Training-step time of the pi0.5 CPU preset against camera resolution, as ratios measured side by side.

The LIBERO lever "more pixels" (docs/results/base_checks.md) changes the prefix: SigLIP small cuts each camera
into 8 px patches, so LIBERO's two cameras give 2 x 64 image tokens at 64 px, 2 x 144 at 96 px and 2 x 256 at
128 px, next to the 64 prompt tokens. The policy is `configs/vla_ext_pi05_tiny_cpu.json` with its
`image_resolution` set to each size, two cameras as LIBERO's (`observation.images.image`, `.image2`), the
preset's batch of 16; a step is forward + backward + AdamW (lerobot-train's update without data loading).
The report also gives the share of the step spent in the prefix's attention scores (softmax and batched
matmuls, from torch.profiler), which grows with the square of the prefix length.

    python benchmarks/image_size.py --output benchmarks/results/image_size.md
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot_policy_vla_ext  # noqa: E402, F401  (registers the types)
import torch  # noqa: E402
from _common import interleaved, machine_line, publish, ratio_cell, rounds_table, value_cell  # noqa: E402
from _pi import features, make_batch, train_step_seconds  # noqa: E402
from lerobot.policies.factory import make_policy_config  # noqa: E402

PRESET = Path(__file__).resolve().parents[1] / "configs" / "vla_ext_pi05_tiny_cpu.json"
CAMERAS = ("observation.images.image", "observation.images.image2")  # LIBERO's, as LeRobot maps them
PATCH = 8  # siglip_small's patch size
ATTENTION_OPS = ("aten::bmm", "aten::_softmax", "aten::_softmax_backward_data")


def make_policy(size: int):
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy

    options = json.loads(PRESET.read_text())["policy"]
    options.pop("type")
    options.update(image_resolution=(size, size), dtype=getattr(torch, options["dtype"]))  # LeRobot 0.7 parses it
    torch.manual_seed(0)
    return VLAExtPI05Policy(make_policy_config("vla_ext_pi05", **options, **features(size, CAMERAS)))


def attention_share(policy, batch: dict) -> float:
    """Fraction of one forward + backward's CPU time in ATTENTION_OPS."""
    from torch.profiler import ProfilerActivity, profile

    policy.train()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        loss, _ = policy.forward(batch)
        loss.backward()
    policy.zero_grad()
    averages = prof.key_averages()
    total = sum(event.self_cpu_time_total for event in averages)
    return sum(event.self_cpu_time_total for event in averages if event.key in ATTENTION_OPS) / total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 96, 128])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (lerobot-vla-main's trainings use 1)")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    for size in args.sizes:
        if size % PATCH:
            parser.error(f"--sizes: {size} is not a multiple of the {PATCH} px patch size")
    torch.set_num_threads(args.threads)

    policies = {size: make_policy(size) for size in args.sizes}
    batches = {
        size: make_batch(args.batch_size, size, cameras=CAMERAS, tokens=policies[size].config.tokenizer_max_length)
        for size in args.sizes
    }
    optimizers = {size: torch.optim.AdamW(policies[size].parameters(), lr=1e-5) for size in args.sizes}
    step = interleaved(
        {size: size for size in args.sizes},
        lambda size: train_step_seconds(policies[size], optimizers[size], batches[size], args.train_steps),
        args.rounds,
    )
    reference = args.sizes[0]
    prompt = policies[reference].config.tokenizer_max_length
    lines = [
        "# pi0.5 CPU preset: training step against camera resolution",
        "",
        f"{machine_line(args.rounds)} {args.threads} torch thread(s), batch {args.batch_size}, "
        f"{args.train_steps} steps per measurement.",
        "",
        f"| cameras | prefix tokens (2 cameras + {prompt} prompt) | training step | ratio to {reference} px | "
        "attention-score share |",
        "|---|---:|---:|---:|---:|",
    ]
    for size in args.sizes:
        tokens = len(CAMERAS) * (size // PATCH) ** 2 + prompt
        share = attention_share(policies[size], batches[size])
        lines.append(
            f"| 2 x {size} px | {tokens} | {value_cell(step[size], digits=0)} | "
            f"{ratio_cell(step[size], step[reference], digits=2)} | {100 * share:.0f} % |"
        )
    lines += ["", *rounds_table("Training step, every round", {f"2 x {size} px": step[size] for size in args.sizes},
                                digits=0)]  # fmt: skip
    publish(lines, args.output)


if __name__ == "__main__":
    main()
