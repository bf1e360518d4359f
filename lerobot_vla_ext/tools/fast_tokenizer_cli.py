"""`lerobot-vla-fast-tokenizer`: fit a FAST action tokenizer on a LeRobotDataset's action chunks, offline.

    lerobot-vla-fast-tokenizer --dataset.repo_id=you/data [--dataset.root=data/mw] --chunk_size=10 \\
        --output_dir=outputs/fast_tokenizer

Every window of `--chunk_size` consecutive actions inside an episode (every `--stride`-th start) is
normalized exactly as the policy's preprocessor will normalize it (LeRobot's NormalizerProcessorStep with the
dataset's stats and `--normalization`), then the tokenizer is fitted (lerobot_vla_ext/backbones/
fast_tokenizer.py: DCT, `--scale`, rounding, BPE to `--vocab_size`). Writes, under --output_dir:
`tokenizer.json`, `tokenizer_config.json`, `fast_tokenizer_config.json` (the tokenizer, plain files), and
`fit_report.json`: chunks used, coefficients per chunk, tokens per chunk (mean, max), compression ratio, and
the round-trip error max |decode(encode(a)) - a| beside its bound sqrt(H) * 0.5 / scale. The folder is
written beside --output_dir and renamed into place when complete; an existing --output_dir is replaced only
with --overwrite, and only when it holds a FAST tokenizer of ours; two fits into one folder cannot run at once.
Load it with `FASTActionTokenizer.from_pretrained(<folder or hub repo id>)`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from lerobot_vla_ext.cli import LeRobotArgumentParser, open_dataset, run_cli
from lerobot_vla_ext.io import staged_folder, write_text_atomic

PROG = "lerobot-vla-fast-tokenizer"
NORMALIZATIONS = ("QUANTILES", "MEAN_STD", "MIN_MAX", "QUANTILE10", "IDENTITY")


def action_chunks(dataset, chunk_size: int, stride: int = 1, max_chunks: int | None = None) -> np.ndarray:
    """(N, chunk_size, D) windows of consecutive actions that stay inside one episode."""
    columns = dataset.hf_dataset.with_format("numpy")
    actions = np.asarray(columns["action"], dtype=np.float32)
    episodes = np.asarray(columns["episode_index"])
    chunks = []
    for episode in np.unique(episodes):
        rows = actions[episodes == episode]
        chunks += [rows[t : t + chunk_size] for t in range(0, len(rows) - chunk_size + 1, stride)]
    if not chunks:
        raise ValueError(f"No episode of {dataset.root} has {chunk_size} actions: lower --chunk_size.")
    stacked = np.stack(chunks)
    if max_chunks is not None and len(stacked) > max_chunks:
        keep = np.random.default_rng(0).choice(len(stacked), max_chunks, replace=False)
        stacked = stacked[np.sort(keep)]
    return stacked


def normalize_actions(chunks: np.ndarray, stats: dict, mode: str) -> np.ndarray:
    """`chunks` through LeRobot's own NormalizerProcessorStep (the step the policy's preprocessor runs)."""
    import torch
    from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor import NormalizerProcessorStep
    from lerobot.processor.converters import create_transition
    from lerobot.utils.constants import ACTION

    feature = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(chunks.shape[-1],))}
    step = NormalizerProcessorStep(features=feature, norm_map={FeatureType.ACTION: NormalizationMode[mode]},
                                   stats={ACTION: stats[ACTION]})  # fmt: skip
    transition = step(create_transition(action=torch.from_numpy(chunks)))
    return transition[TransitionKey.ACTION].numpy().astype(np.float64)


def fit_report(tokenizer, chunks: np.ndarray) -> dict:
    tokens = tokenizer(chunks)
    decoded = tokenizer.decode(tokens)
    lengths = np.array([len(t) for t in tokens])
    _, horizon, dim = chunks.shape
    return {
        "chunks": int(len(chunks)), "chunk_size": int(horizon), "action_dim": int(dim),
        "coefficients_per_chunk": int(horizon * dim), "tokens_per_chunk_mean": float(lengths.mean()),
        "tokens_per_chunk_max": int(lengths.max()), "compression": float(horizon * dim / lengths.mean()),
        "round_trip_max_abs_error": float(np.abs(decoded - chunks).max()),
        "round_trip_bound": tokenizer.rounding_bound(horizon), "alphabet_size": tokenizer.alphabet_size,
        "bpe_vocab_size": int(len(tokenizer.bpe_tokenizer)),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = LeRobotArgumentParser(prog=PROG, description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument(
        "--dataset.repo_id",
        dest="repo_id",
        default=None,
        help="the dataset's repo id ($HF_LEROBOT_HOME/<repo_id> or the hub without --dataset.root)",
    )
    parser.add_argument("--dataset.root", dest="dataset_root", default=None, help="a local LeRobot dataset folder")
    parser.add_argument("--chunk_size", type=int, default=50, help="H, the policy's chunk_size (default: %(default)s)")
    parser.add_argument("--normalization", choices=NORMALIZATIONS, default="QUANTILES",
                        help="the policy's ACTION normalization mode; the FAST paper maps the 1st and 99th "
                        "quantiles to -1 and 1 (QUANTILES, the default)")  # fmt: skip
    parser.add_argument("--scale", type=float, default=10.0, help="DCT scale before rounding (paper: 10)")
    parser.add_argument("--vocab_size", type=int, default=1024, help="BPE vocabulary size (paper: 1024)")
    parser.add_argument("--stride", type=int, default=1, help="step between chunk starts (default: %(default)s)")
    parser.add_argument("--max_chunks", type=int, default=None, help="fit on a random subset of this many chunks")
    parser.add_argument("--output_dir", type=Path, required=True)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --output_dir that holds a FAST tokenizer of ours")  # fmt: skip
    parser.add_config_path()
    args = parser.parse_args(argv)
    for name in ("chunk_size", "stride", "vocab_size") + (("max_chunks",) if args.max_chunks is not None else ()):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")

    def fit() -> int:
        from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer

        dataset = open_dataset(args.repo_id, args.dataset_root)
        if "action" not in (dataset.meta.stats or {}) and args.normalization != "IDENTITY":
            raise ValueError(
                f"The dataset at {dataset.root} has no action statistics (meta/stats.json), which --normalization "
                f"{args.normalization} needs: use a dataset with its stats (LeRobot writes them when it finalizes one)."
            )
        chunks = normalize_actions(action_chunks(dataset, args.chunk_size, args.stride, args.max_chunks),
                                   dataset.meta.stats, args.normalization)  # fmt: skip
        tokenizer = FASTActionTokenizer.fit(chunks, args.scale, args.vocab_size, normalization=args.normalization)
        report = fit_report(tokenizer, chunks) | {"dataset": args.repo_id or str(dataset.root)}
        with staged_folder(args.output_dir, PROG, "--output_dir", args.overwrite, replaceable) as staged:
            tokenizer.save_pretrained(staged)
            write_text_atomic(staged / "fit_report.json", json.dumps(report, indent=2) + "\n")
        print(json.dumps(report, indent=2))
        return 0

    def replaceable(folder: Path) -> None:
        from lerobot_vla_ext.backbones.fast_tokenizer import CONFIG_NAME

        if not (folder / CONFIG_NAME).is_file():
            entries = sorted(p.name for p in folder.iterdir())[:5] if folder.is_dir() else "a file"
            raise FileExistsError(
                f"Refusing to replace --output_dir {folder}: it is not a FAST tokenizer folder of ours (no "
                f"{CONFIG_NAME}; it holds {entries}). Choose another --output_dir."
            )

    if args.output_dir.exists() and not args.overwrite:  # before the dataset is read
        parser.error(f"--output_dir {args.output_dir} already exists; pass --overwrite to replace it, or choose "
                     "another --output_dir.")  # fmt: skip

    return run_cli(PROG, fit)


if __name__ == "__main__":
    sys.exit(main())
