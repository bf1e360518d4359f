"""`lerobot-vla-probe`: per-layer semantic and dynamics probes of one checkpoint, or two overlaid.

    lerobot-vla-probe --policy.path=outputs/base/checkpoints/last/pretrained_model \\
        --compare.path=outputs/swol/checkpoints/last/pretrained_model \\
        --dataset.root=data/mw --layers=all --output-dir=outputs/probes

Writes, under --output-dir: `features_<name>.safetensors` (cached per checkpoint; reused when the
checkpoint, dataset and layers match, unless --recompute), `probes.csv`, `probes.md` and `probes.png`
(accuracy and MSE per layer, train dashed and test solid, one colour per checkpoint).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING

from lerobot_vla_ext.checks import require_extra
from lerobot_vla_ext.cli import (
    checkpoint_comparison_parser,
    open_dataset,
    resolve_comparison,
    run_cli,
)
from lerobot_vla_ext.io import atomic_path, check_writable, fingerprint
from lerobot_vla_ext.tools.probe_config import ProbeConfig

# torch, the probes and the checkpoint loader are imported where they are used: `--help` answers without them
if TYPE_CHECKING:
    import torch


def parse_layers(text: str, depth: int) -> list[int]:
    if text == "all":
        return list(range(depth + 1))
    try:
        layers = sorted({int(part) for part in text.split(",")})
    except ValueError as error:
        raise ValueError(f"`--layers` must be 'all' or comma-separated integers. Got {text!r}.") from error
    if layers[0] < 0 or layers[-1] > depth:
        raise ValueError(f"`--layers` must lie in [0, {depth}] (layer 0 = embeddings). Got {text!r}.")
    return layers


def load_policy(path: str | Path, device: str):
    from lerobot_vla_ext.tools.loading import load_checkpoint

    config, policy, preprocessor, _ = load_checkpoint(path, device)
    if not hasattr(getattr(policy, "model", None), "paligemma_with_expert"):
        raise ValueError(f"{path}: `{config.type}` is not a pi0 / pi0.5-family policy (no PaliGemma VLM to probe).")
    return policy, preprocessor


def extract_features(policy_path: str | Path, dataset, layer_text: str, batch_size: int, max_frames: int | None,
                     device: str, frame_stride: int = 1) -> dict[str, torch.Tensor]:  # fmt: skip
    """Each requested layer's perception features on the dataset's frames (float16), with the frames' pad
    masks, episode / frame / task indices and normalized actions: the frames a probe at `frame_stride` needs
    (`strided_frames`), the first `max_frames` of them."""
    import torch
    from tqdm import tqdm

    from lerobot_vla_ext.tools.loading import check_dataset_fits
    from lerobot_vla_ext.tools.probes import prefix_layer_features, strided_frames

    policy, preprocessor = load_policy(policy_path, device)
    check_dataset_fits(policy.config, dataset, policy_path)
    depth = len(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    layers = parse_layers(layer_text, depth)
    frames = strided_frames(torch.as_tensor(dataset.hf_dataset["frame_index"]), frame_stride).nonzero().squeeze(-1)
    subset = torch.utils.data.Subset(dataset, frames[:max_frames].tolist())
    loader = torch.utils.data.DataLoader(subset, batch_size=batch_size)
    parts: dict[str, list[torch.Tensor]] = {}
    for raw in tqdm(loader, desc=f"features {Path(policy_path).name}"):
        batch = preprocessor(dict(raw))
        features, mask = prefix_layer_features(policy, batch, layers)
        values = {f"layer_{layer}": features[layer].to("cpu", torch.float16) for layer in layers}
        values |= {"mask": mask.cpu(), "action": batch["action"].cpu().float()}
        values |= {key: raw[key].long() for key in ("episode_index", "frame_index", "task_index")}
        for key, value in values.items():
            parts.setdefault(key, []).append(value)
    return {key: torch.cat(value) for key, value in parts.items()}


def cached_features(args, policy_path: Path, name: str, dataset) -> dict[str, torch.Tensor]:
    """Features from `features_<name>.safetensors` when it was made from the same inputs, else extracted. The
    key holds the checkpoint's and the dataset's content fingerprints (of the local folders they were read
    from: a hub repo's cached snapshot), so remaking either in place (same paths, new contents) extracts
    again."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    path = args.output_dir / f"features_{name}.safetensors"
    root = Path(dataset.root)
    key = {"policy": str(policy_path.resolve()), "dataset": str(root.resolve()),
           "policy_fingerprint": fingerprint(policy_path), "dataset_fingerprint": fingerprint(root),
           "layers": args.layers, "max_frames": str(args.max_frames),
           "frame_stride": str(args.frame_stride)}  # fmt: skip
    if path.exists() and not args.recompute:
        with safe_open(str(path), "pt") as handle:
            if handle.metadata() == key:
                return {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118
    features = extract_features(
        policy_path, dataset, args.layers, args.batch_size, args.max_frames, args.device, args.frame_stride
    )
    with atomic_path(path) as tmp:  # a crash never leaves a half-written cache
        save_file({k: v.contiguous() for k, v in features.items()}, str(tmp), metadata=key)
    return features


def probe_all(features: dict[str, torch.Tensor], config: ProbeConfig, episodes: list[dict] | None = None) -> list[dict]:
    """Both probes at every cached layer. With a maker record's `episodes`, the instruction split (test on
    held-out paraphrases, labels = tasks); without, the episode split (labels = the dataset's task index). At
    `config.frame_stride` k the semantic probe sees the frames t = 0, k, 2k, ... and the dynamics probe their pairs
    (t, t + 1)."""
    from tqdm import tqdm

    from lerobot_vla_ext.tools.probes import (
        dynamics_probe,
        episode_split,
        instruction_split,
        next_frame_pairs,
        semantic_probe,
    )

    if episodes is not None:
        test, labels = instruction_split(features["episode_index"], episodes)
    else:
        test = episode_split(features["episode_index"], features["task_index"], config.test_fraction, config.seed)
        labels = features["task_index"]
        if not test.any():
            raise ValueError("No task has two or more episodes: the episode split leaves nothing to test on.")
    anchors = (features["frame_index"] % config.frame_stride == 0).nonzero().squeeze(-1)
    first, second = next_frame_pairs(features["episode_index"], features["frame_index"])
    starts = features["frame_index"][first] % config.frame_stride == 0
    pairs = first[starts], second[starts]
    layers = sorted(int(k.removeprefix("layer_")) for k in features if k.startswith("layer_"))
    rows = []
    for layer in tqdm(layers, desc="probes"):
        x, mask = features[f"layer_{layer}"], features["mask"]
        row = {"layer": layer, **semantic_probe(x[anchors], mask[anchors], labels[anchors], test[anchors], config)}
        rows.append(row | dynamics_probe(x, mask, features["action"], pairs, test, config))
    return rows


def write_report(results: dict[str, list[dict]], output_dir: Path, header: str) -> None:
    require_extra("matplotlib", "tools", "The probe plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fields = ["train_accuracy", "test_accuracy", "train_mse", "test_mse"]
    with open(output_dir / "probes.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["checkpoint", "layer", *fields])
        for name, rows in results.items():
            for row in rows:
                writer.writerow([name, row["layer"], *(f"{row[f]:.4f}" for f in fields)])
    lines = [
        f"# Layer-wise probes\n\n{header}\n",
        "| checkpoint | layer | semantic acc. train | test | dynamics MSE train | test |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in results.items():
        lines += [f"| {name} | {r['layer']} | " + " | ".join(f"{r[f]:.3f}" for f in fields) + " |" for r in rows]
    (output_dir / "probes.md").write_text("\n".join(lines) + "\n")
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for (name, rows), colour in zip(results.items(), ("tab:blue", "tab:orange"), strict=False):
        layers = [r["layer"] for r in rows]
        for axis, metric in ((left, "accuracy"), (right, "mse")):
            axis.plot(layers, [r[f"test_{metric}"] for r in rows], "-o", color=colour, label=f"{name} test")
            axis.plot(layers, [r[f"train_{metric}"] for r in rows], "--", color=colour, label=f"{name} train")
    for axis in (left, right):
        axis.set_xticks(sorted({r["layer"] for rows in results.values() for r in rows}))
    left.set(title="semantic probe (task)", xlabel="layer (0 = embeddings)", ylabel="accuracy")
    right.set(title="dynamics probe (action from t, t+1)", xlabel="layer (0 = embeddings)", ylabel="MSE")
    left.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(output_dir / "probes.png", dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    return run_cli("lerobot-vla-probe", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = checkpoint_comparison_parser("lerobot-vla-probe", __doc__)
    parser.add_argument("--layers", default="all", help="'all' or e.g. '0,9,18'")
    parser.add_argument(
        "--split", choices=("instruction", "episode"), default="instruction",
        help="instruction: test on held-out paraphrased instructions (the paper's protocol; needs a dataset made "
        "with --instructions-per-task > 1); episode: held-out episodes, instructions shared (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/probes"))
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument(
        "--frame-stride", type=int, default=ProbeConfig.frame_stride,
        help="probe the frames t = 0, k, 2k, ... of each episode (semantic) and their pairs (t, t + 1) (dynamics), "
        "extracting only those: a k-times larger dataset at the same probe cost (default: %(default)s, every frame)",
    )  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--semantic-epochs", type=int, default=ProbeConfig.semantic_epochs)
    parser.add_argument("--dynamics-epochs", type=int, default=ProbeConfig.dynamics_epochs)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--recompute", action="store_true", help="ignore cached features")
    args = parser.parse_args(argv)
    for name in ("batch_size", "semantic_epochs", "dynamics_epochs", "frame_stride") + (
        ("max_frames",) if args.max_frames is not None else ()
    ):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    checkpoints = resolve_comparison(args)
    if args.output_dir.exists() and not args.output_dir.is_dir():
        raise FileExistsError(f"`--output_dir` {args.output_dir} is a file, not a folder.")
    check_writable(args.output_dir / "probes.md", "`--output_dir`")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    dataset = open_dataset(args.repo_id, args.dataset_root)
    config = ProbeConfig(semantic_epochs=args.semantic_epochs, dynamics_epochs=args.dynamics_epochs, seed=args.seed,
                         frame_stride=args.frame_stride)  # fmt: skip
    episodes = None
    if args.split == "instruction":
        from lerobot_vla_ext.maker_record import read_maker_record

        try:
            episodes = read_maker_record(dataset.root)["episodes"]
        except FileNotFoundError:
            raise ValueError(
                f"`--split=instruction` needs a dataset made by `lerobot-vla-data metaworld --instructions_per_task "
                f"n` (n > 1), whose meta/vla_ext_maker.json records each episode's paraphrase; {dataset.root} has "
                "none. Use `--split=episode` for other datasets."
            ) from None
    results = {}
    for role, path in checkpoints.items():
        name = f"{role}_{json.loads((path / 'config.json').read_text())['type']}"
        results[name] = probe_all(cached_features(args, path, name, dataset), config, episodes)
    split = ("held-out paraphrased instructions (1 of each task's)" if episodes is not None
             else f"episode, {config.test_fraction:.0%} test")  # fmt: skip
    if config.frame_stride > 1:
        k = config.frame_stride
        split += f"; frames t = 0, {k}, {2 * k}, ... of each episode (and t + 1, for the dynamics pairs)"
    header = (f"Dataset {args.repo_id or dataset.root} ({len(dataset)} frames, {dataset.meta.total_episodes} episodes, "
              f"{dataset.meta.total_tasks} instructions); split by {split}; "
              f"epochs {config.semantic_epochs} / {config.dynamics_epochs}.")  # fmt: skip
    write_report(results, args.output_dir, header)
    print((args.output_dir / "probes.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
