"""`lerobot-vla-replay`: a checkpoint's open-loop action error on a dataset's own frames, or two side by side.

    lerobot-vla-replay --policy.path=outputs/train/pi05/checkpoints/last/pretrained_model \\
        --dataset.root=outputs/main/datasets/libero --episodes=0,1 --output=outputs/replay.json

Each frame of the chosen episodes goes through the checkpoint's saved preprocessor as evaluation sees it (no
SO(3) augmentation). The policy predicts its action chunk from that frame alone (`predict_action_chunk`, state
reset per batch, seeded), the saved postprocessor unnormalizes it, and it is compared with the dataset's next
`chunk_size` actions; steps past the episode's end (LeRobot's padding) are left out. A memory policy (`mvp`)
starts each batch with an empty memory, so its replay measures the chunk it predicts at an episode's first
step from the frame it is given (its history masked), not with the memory a rollout builds. Per action dimension:
the mean |error| of the first action and of the whole chunk, the mean signed error (a bias), and the data's
mean |action| for scale.

What it tells apart: if these errors are small while closed-loop evaluation fails, the failure is compounding
error in closed loop; if they are large on the very frames the policy trained on, the fit itself is loose (or
the inputs differ from training's).
"""

from __future__ import annotations

import json

from lerobot_vla_ext.cli import (
    add_json_output,
    check_json_output,
    checkpoint_comparison_parser,
    open_dataset,
    resolve_comparison,
    run_cli,
)
from lerobot_vla_ext.io import write_text_atomic
from lerobot_vla_ext.tools.loading import check_dataset_fits, evaluation_inputs, load_checkpoint


def parse_episodes(text: str | None, total: int) -> list[int] | None:
    """`--episodes`: None (every episode) or the sorted episode indices of a comma list, each in [0, total)."""
    if text is None:
        return None
    try:
        episodes = sorted({int(part) for part in text.split(",")})
    except ValueError:
        raise ValueError(f"`--episodes` must be comma-separated episode indices. Got {text!r}.") from None
    if episodes[0] < 0 or episodes[-1] >= total:
        raise ValueError(f"`--episodes` must lie in [0, {total - 1}] (the dataset has {total}). Got {text!r}.")
    return episodes


def replay(policy, preprocessor, postprocessor, dataset, frames: list[int], batch_size: int, seed: int) -> dict:
    """The open-loop error of `policy` on the dataset frames `frames` (see the module docstring): per action
    dimension `first_action_mae`, `chunk_mae`, `chunk_bias`, `data_mean_abs`; per chunk step `step_mae` (mean
    over dimensions); `frames` and `samples` (frame-step pairs compared)."""
    import torch  # here, not at the top: `--help` answers without importing torch

    with torch.no_grad():
        return _replay(policy, preprocessor, postprocessor, dataset, frames, batch_size, seed)


def _replay(policy, preprocessor, postprocessor, dataset, frames: list[int], batch_size: int, seed: int) -> dict:
    import torch
    from tqdm import tqdm

    torch.manual_seed(seed)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, frames), batch_size=batch_size)
    sums: dict[str, torch.Tensor] = {}
    for raw in tqdm(loader, desc="replay"):
        target, pad = raw["action"].float(), raw["action_is_pad"].bool()  # (B, C, D), (B, C)
        policy.reset()
        predicted = postprocessor(policy.predict_action_chunk(evaluation_inputs(preprocessor, raw)))
        predicted = predicted.to("cpu", torch.float32)
        steps = min(predicted.shape[1], target.shape[1])
        error, valid = predicted[:, :steps] - target[:, :steps], (~pad[:, :steps]).float()
        parts = {
            "abs": (error.abs() * valid[..., None]).sum((0, 1)),
            "signed": (error * valid[..., None]).sum((0, 1)),
            "count": valid.sum(),
            "first_abs": (error[:, 0].abs() * valid[:, :1]).sum(0),
            "first_count": valid[:, 0].sum(),
            "data_abs": (target[:, :steps].abs() * valid[..., None]).sum((0, 1)),
            "step_abs": (error.abs().mean(-1) * valid).sum(0),
            "step_count": valid.sum(0),
        }
        for key, value in parts.items():
            sums[key] = sums[key] + value if key in sums else value
    return {
        "first_action_mae": (sums["first_abs"] / sums["first_count"]).tolist(),
        "chunk_mae": (sums["abs"] / sums["count"]).tolist(),
        "chunk_bias": (sums["signed"] / sums["count"]).tolist(),
        "data_mean_abs": (sums["data_abs"] / sums["count"]).tolist(),
        "step_mae": (sums["step_abs"] / sums["step_count"].clamp(min=1)).tolist(),
        "frames": len(frames),
        "samples": int(sums["count"]),
    }


def table(results: dict[str, dict], names: list[str] | None) -> str:
    rows = ["| checkpoint | dimension | data mean abs | first-action MAE | chunk MAE | chunk bias |",
            "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for checkpoint, result in results.items():
        for dim, values in enumerate(zip(result["data_mean_abs"], result["first_action_mae"], result["chunk_mae"],
                                         result["chunk_bias"], strict=True)):  # fmt: skip
            name = names[dim] if names and dim < len(names) else str(dim)
            rows.append(f"| {checkpoint} | {name} | " + " | ".join(f"{v:.4f}" for v in values) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    return run_cli("lerobot-vla-replay", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = checkpoint_comparison_parser("lerobot-vla-replay", __doc__)
    parser.add_argument("--episodes", default=None, help="comma list of episode indices (default: every episode)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0, help="seeds the policy's sampling noise")
    parser.add_argument("--device", default="cpu")
    add_json_output(parser, "the results")
    args = parser.parse_args(argv)
    if args.batch_size < 1:
        parser.error(f"--batch_size must be >= 1, got {args.batch_size}")
    check_json_output(args.output)
    results = {}
    names = None
    for role, path in resolve_comparison(args).items():
        config, policy, preprocessor, postprocessor = load_checkpoint(path, args.device)
        if not config.action_delta_indices:
            raise ValueError(f"{path}: `{config.type}` predicts no action chunk (its action_delta_indices are empty).")
        # The frame alone, as the policy sees one at evaluation (no history, no future frame), and the
        # next chunk_size actions to compare with.
        dataset = open_dataset(args.repo_id, args.dataset_root, policy_config=config, keys=("action",))
        check_dataset_fits(config, dataset, path)
        episodes = parse_episodes(args.episodes, dataset.meta.total_episodes)
        frames = list(range(len(dataset)))
        if episodes is not None:
            import torch

            chosen = torch.isin(torch.as_tensor(dataset.hf_dataset["episode_index"]), torch.tensor(episodes))
            frames = chosen.nonzero().squeeze(-1).tolist()
        results[getattr(args, f"{role}_path")] = replay(
            policy, preprocessor, postprocessor, dataset, frames, args.batch_size, args.seed
        )
        names = dataset.meta.features["action"].get("names")
    print(table(results, names if isinstance(names, list) else None))
    if args.output:
        write_text_atomic(args.output, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
