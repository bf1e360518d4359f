"""How big W and g are where GateFlow sits: the scale of H and the gate under each `gate_input_norm`.

GateFlow's g = exp(-W / tau) carries a signal only where W is of order tau = 1. W is the sliced squared
Wasserstein distance between P_obs(H) and P_act(A*), so it grows with the scale of H. This script measures,
on one batch:

1. LeRobot's pi0.5 at its real sizes (gemma_2b + gemma_300m, SigLIP so400m, 224 px, 2 cameras, random
   weights as LeRobot's constructors initialize them; no hub), H at both `gate_layer` readings (-1: the
   stream entering the last layer; 0: the prefix embeddings);
2. optionally a trained tiny checkpoint (`--checkpoint`, e.g. the main job's gf_vla run), on its dataset's
   first batch (`--dataset-root`).

For each: the mean per-token norm of what P_obs reads, W and g with P_obs / P_act at their initialization
(what training starts from), under gate_input_norm = none, input_norm and rms.

    python benchmarks/gate_scale.py --output docs/results/gate_scale.md
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot_policy_vla_ext  # noqa: E402, F401  (registers the types)
import torch  # noqa: E402
from _common import publish  # noqa: E402
from lerobot.policies.factory import make_policy_config  # noqa: E402

from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers  # noqa: E402
from lerobot_vla_ext.tools.main_job.report import machine_description  # noqa: E402

NORMS = ("none", "input_norm", "rms")


def prefix_stream(model, images, img_masks, tokens, masks, layer: int):
    """H entering VLM layer `layer` (0 = the embeddings) and the prefix's real-token mask."""
    embeddings, pad, att = model.embed_prefix(images, img_masks, tokens, masks)
    mask_4d, position_ids = prefix_attention(pad, att)
    language_model = model.paligemma_with_expert.paligemma.model.language_model
    return run_vlm_layers(language_model, embeddings, 0, layer, mask_4d, position_ids).float(), pad


@torch.no_grad()
def measure(model, hidden, pad, actions, action_mask) -> list[dict]:
    rows = []
    original = model.config.gate_input_norm
    for norm in NORMS:
        model.config.gate_input_norm = norm
        torch.manual_seed(0)
        draws = model._draws(actions.shape[0], actions.device)
        _, telemetry = model._gate(hidden, actions, pad, action_mask, 1.0, draws)
        rows.append({"norm": norm, **{k.split("/")[1]: float(v) for k, v in telemetry.items()}})
    model.config.gate_input_norm = original
    return rows


def real_size_rows(layers: list[int]) -> tuple[dict, float]:
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPytorch

    started = time.perf_counter()
    cameras, batch, text = 2, 1, 48
    features = {
        "input_features": {f"observation.images.cam{i}": _visual(224) for i in range(cameras)}
        | {"observation.state": _state(8)},
        "output_features": {"action": _action(7)},
    }
    config = make_policy_config("gf_vla", device="cpu", dtype=torch.bfloat16, **features)  # fp32 needs > 20 GB here
    torch.manual_seed(0)
    model = GFVLAPytorch(config).eval()
    images = [torch.rand(batch, 3, 224, 224) * 2 - 1 for _ in range(cameras)]  # SigLIP's [-1, 1]
    img_masks = [torch.ones(batch, dtype=torch.bool) for _ in range(cameras)]
    tokens = torch.randint(0, 257_152, (batch, text))
    masks = torch.ones(batch, text, dtype=torch.bool)
    actions = torch.nn.functional.pad(torch.randn(batch, config.chunk_size, 7), (0, config.max_action_dim - 7))
    results = {}
    depth = config.vlm_gemma.depth
    for layer in layers:
        model.paligemma_with_expert.gate_layer = layer % depth
        model.config.gate_layer = layer
        hidden, pad = prefix_stream(model, images, img_masks, tokens, masks, layer % depth)
        results[layer] = measure(model, hidden, pad, actions, None)
    return results, time.perf_counter() - started


def checkpoint_rows(path: str, dataset_root: str, layers: list[int]) -> dict:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    config = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=path)
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/gate_scale", root=dataset_root)
    dataset = LeRobotDataset(
        "local/gate_scale", root=dataset_root, delta_timestamps=resolve_delta_timestamps(config, meta)
    )
    raw = torch.utils.data.default_collate([dataset[i] for i in range(0, len(dataset), max(1, len(dataset) // 16))])
    batch = preprocessor(dict(raw))
    images, img_masks = policy._preprocess_images(batch)
    actions = policy.prepare_action(batch)
    model, results, depth = policy.model, {}, policy.config.vlm_gemma.depth
    for layer in layers:
        model.paligemma_with_expert.gate_layer = layer % depth
        model.config.gate_layer = layer
        hidden, pad = prefix_stream(model, images, img_masks, batch[OBS_LANGUAGE_TOKENS],
                                    batch[OBS_LANGUAGE_ATTENTION_MASK], layer % depth)  # fmt: skip
        results[layer] = measure(model, hidden, pad, actions, None)
    return results


def _visual(size):
    from lerobot.configs import FeatureType, PolicyFeature

    return PolicyFeature(FeatureType.VISUAL, (3, size, size))


def _state(dim):
    from lerobot.configs import FeatureType, PolicyFeature

    return PolicyFeature(FeatureType.STATE, (dim,))


def _action(dim):
    from lerobot.configs import FeatureType, PolicyFeature

    return PolicyFeature(FeatureType.ACTION, (dim,))


def table(title: str, results: dict) -> list[str]:
    lines = [
        f"### {title}",
        "",
        "| gate_layer | gate_input_norm | mean token norm | W | g |",
        "|---|---|---:|---:|---:|",
    ]
    for layer, rows in results.items():
        for row in rows:
            lines.append(f"| {layer} | {row['norm']} | {row['hidden_norm']:.3g} | {row['wasserstein']:.3g} | "
                         f"{row['gate_mean']:.3g} |")  # fmt: skip
    return [*lines, ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layers", default="-1,0", help="gate_layer readings to measure")
    parser.add_argument("--checkpoint", default=None, help="a trained gf_vla pretrained_model folder")
    parser.add_argument("--dataset-root", default=None, help="the checkpoint's dataset")
    parser.add_argument("--skip-real-size", action="store_true")
    parser.add_argument("--output", default=None)
    args = parser.parse_args()
    layers = [int(v) for v in args.layers.split(",")]
    lines = ["# GateFlow's gate scale", "", f"Machine: {machine_description()}.", "",
             "Command: `python benchmarks/gate_scale.py " + " ".join(
                 f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items() if v not in (None, False)
                 and k != "output") + "`", ""]  # fmt: skip
    if not args.skip_real_size:
        results, seconds = real_size_rows(layers)
        lines += table(f"pi0.5 at LeRobot's sizes (bfloat16), random weights, 2 x 224 px cameras + 48 tokens, batch 1 "
                       f"({seconds:.0f} s)",
                       results)  # fmt: skip
    if args.checkpoint:
        lines += table(
            f"Trained checkpoint {args.checkpoint}", checkpoint_rows(args.checkpoint, args.dataset_root, layers)
        )
    publish(lines, args.output)


if __name__ == "__main__":
    main()
