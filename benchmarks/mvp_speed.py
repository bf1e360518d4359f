"""MVP select_action latency and peak memory vs memory length K (0, 8, 128), side by side in one run.

The policy is the memory-cue CPU preset (configs/mvp_memory_cue_cpu.json: small CNN, 2-layer LM of width 64,
DiT width 64) on 32x32 frames, one env. `select_action` re-plans every step (n_action_steps = 1: the
worst case) and with the preset's chunking (2 of 4 actions executed); each step encodes only the new frame,
the K past frames come pooled from the ring buffer. Peak memory is the process's maximum RSS, each K
measured in its own subprocess. A second table times the parts of a re-planning step alone (`breakdown`): the
new frame's encoding, the LM over the window, the DiT's sampling. The LM attends with SDPA (eager attention
only for the attention analysis); `benchmarks/paper_size.py --part mvp` measures the same at CogACT's size.

    python benchmarks/mvp_speed.py --output benchmarks/results/mvp_speed.md
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

CONFIG = Path(__file__).parents[1] / "configs" / "mvp_memory_cue_cpu.json"


def observation() -> dict:
    import torch

    return {
        "observation.image": torch.rand(1, 3, 32, 32),
        "observation.language.tokens": torch.randint(4, 260, (1, 40)),
        "observation.language.attention_mask": torch.ones(1, 40, dtype=torch.bool),
    }


def make_policy(history: int, n_action_steps: int):
    import lerobot_policy_vla_ext  # noqa: F401
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_policy_config
    from lerobot_policy_vla_ext.mvp.modeling_mvp import MVPPolicy

    options = json.loads(CONFIG.read_text())["policy"]
    options.pop("type")
    options.update(vision_backbones=tuple(options["vision_backbones"]), pool_size=tuple(options["pool_size"]),
                   history_length=history, n_action_steps=n_action_steps)  # fmt: skip
    features = dict(
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    torch.manual_seed(0)
    return MVPPolicy(make_policy_config("mvp", **options, **features)).eval()


def measure(history: int, n_action_steps: int, steps: int) -> float:
    """Seconds per select_action after the memory is full (history steps warm-up)."""
    import torch

    policy = make_policy(history, n_action_steps)
    obs = observation()
    with torch.no_grad():
        for _ in range(history + 2):  # fill the memory
            policy.select_action(obs)
        start = time.perf_counter()
        for _ in range(steps):
            policy.select_action(obs)
    return (time.perf_counter() - start) / steps


def breakdown(policy, observation: dict, calls: int) -> dict[str, float]:
    """Seconds per call of the parts of a re-planning `select_action` (memory full): the new frame's encoding
    (vision towers, projector, pooling), the LM over the window (eq. 9's cognition feature, the memory's
    gather included), and the DiT's DDIM sampling with guidance."""
    import torch

    with torch.no_grad():
        current, pooled = policy._current(observation)  # noqa: SLF001
        feature, _ = policy.memory_feature(observation, current, pooled)
        parts = {
            "encode frame": lambda: policy._current(observation),  # noqa: SLF001
            "LM over the window": lambda: policy.memory_feature(observation, current, pooled),
            "DiT sampling": lambda: policy.model.head.sample(feature),
        }
        seconds = {}
        for name, part in parts.items():
            start = time.perf_counter()
            for _ in range(calls):
                part()
            seconds[name] = (time.perf_counter() - start) / calls
    return seconds


def child(history: int, steps: int) -> None:
    """Subprocess entry: latency with re-planning every step, and the peak RSS."""
    seconds = measure(history, 1, steps)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": seconds, "peak_mb": peak_mb}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--lengths", type=int, nargs="+", default=[0, 8, 128])
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.steps)
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from _common import interleaved, machine_line, publish, ratio_cell, rounds_table, value_cell

    replan = interleaved({k: k for k in args.lengths}, lambda k: measure(k, 1, args.steps), args.rounds)
    chunked = interleaved({k: k for k in args.lengths}, lambda k: measure(k, 2, args.steps), args.rounds)
    import torch

    parts = {}
    for k in args.lengths:
        policy, obs = make_policy(k, 1), observation()
        with torch.no_grad():
            for _ in range(k + 2):  # fill the memory
                policy.select_action(obs)
        parts[k] = breakdown(policy, obs, args.steps)
    peaks = {}
    for k in args.lengths:
        out = subprocess.run([sys.executable, __file__, "--child", str(k), "--steps", "5"], capture_output=True,
                             text=True, check=True).stdout  # fmt: skip
        peaks[k] = json.loads(out.strip().splitlines()[-1])["peak_mb"]
    base = args.lengths[0]
    lines = [
        "# MVP select_action latency and memory vs K",
        "",
        machine_line(args.rounds),
        "",
        "Preset configs/mvp_memory_cue_cpu.json, 32x32 frames, 1 env; latency after the memory is full.",
        "",
        f"| K | re-plan every step | ratio to K = {base} | chunked (2 of 4) | ratio | peak RSS |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for k in args.lengths:
        lines.append(
            f"| {k} | {value_cell(replan[k])} | {ratio_cell(replan[k], replan[base])} | {value_cell(chunked[k])} | "
            f"{ratio_cell(chunked[k], chunked[base])} | {peaks[k]:.0f} MB |"
        )
    names = list(parts[base])
    lines += [
        "",
        *rounds_table(
            "Every round",
            {
                f"K = {k}, {how}": results[k]
                for k in args.lengths
                for how, results in (("re-plan", replan), ("chunked", chunked))
            },
        ),  # fmt: skip
        f"Where a re-planning step goes (each part timed alone, {args.steps} calls, after the rounds above):",
        "",
        "| K | " + " | ".join(names) + " |",
        "|---:|" + "---:|" * len(names),
    ]
    for k in args.lengths:
        total = sum(parts[k].values())
        cells = [f"{1e3 * parts[k][name]:.1f} ms ({100 * parts[k][name] / total:.0f} %)" for name in names]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    publish(lines, args.output)


if __name__ == "__main__":
    main()
