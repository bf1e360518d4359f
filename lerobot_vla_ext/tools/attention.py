"""MVP's attention analysis (paper: OpenReview Yz2DnYBJXd, appendix A.4, Fig. 5) and `lerobot-vla-attention`.

The share of the cognition token's attention (the query whose last hidden state is f_t) on the current frame,
the past frames, the past actions and the language, averaged over heads, over the LM's layers (`layers="all"`,
default) or the last one, and over frames. Padded history gets no attention (it is masked), so frames are
taken where the whole history exists (frame index >= sK).

The inputs are evaluation inputs for every checkpoint alike: the saved preprocessor runs with its SO(3)
augmentation switched off and without autograd (`evaluation_inputs`), so an SO(3)-trained checkpoint is
analysed on the same unrotated history as one trained without it. Pass a dataset the checkpoints were not
trained on (the paper: 20 evaluation examples), e.g. one made with another `--seed`.

    lerobot-vla-attention --policy.path=outputs/mvp_so3/.../pretrained_model \\
        --compare.path=outputs/mvp_noso3/.../pretrained_model --dataset.root=data/cue --num-samples 20
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:  # torch is imported where it is used: `--help` answers without it
    from torch import Tensor


def reported_segments() -> tuple[int, ...]:
    """The segments whose shares are reported: current frame, past frames, past actions, language."""
    from lerobot_vla_ext.methods.memory import CURRENT, LANGUAGE, PAST_ACTION, PAST_FRAME

    return (CURRENT, PAST_FRAME, PAST_ACTION, LANGUAGE)


def cognition_attention_shares(attentions: tuple[Tensor, ...], segments: Tensor, layers: str = "all") -> Tensor:
    """(B, len(REPORTED)) attention shares of the last query (the cognition token) per segment.

    attentions: per LM layer (B, heads, S, S) softmax weights; segments (S,) segment ids of the keys.
    """
    import torch

    if layers not in ("all", "last"):
        raise ValueError(f"`layers` must be 'all' or 'last'. Got {layers!r}.")
    chosen = attentions if layers == "all" else attentions[-1:]
    weights = torch.stack([a[:, :, -1].float() for a in chosen]).mean(dim=(0, 2))  # (B, S): layers, heads
    return torch.stack([weights[:, segments == seg].sum(-1) for seg in reported_segments()], dim=-1)


def attention_shares(policy, batches, layers: str = "all") -> dict[str, float]:
    """Mean shares over the samples of `batches` (preprocessed training-format batches, with history)."""
    import torch

    from lerobot_vla_ext.methods.memory import SEGMENT_NAMES

    policy.eval()
    rows = []
    with torch.no_grad():
        for batch in batches:
            _, (attentions, segments, _) = policy.training_feature(batch, output_attentions=True)
            rows.append(cognition_attention_shares(attentions, segments, layers))
    shares = torch.cat(rows).mean(0)
    return {SEGMENT_NAMES[seg]: float(value) for seg, value in zip(reported_segments(), shares, strict=True)}


def sample_batches(policy_path: str | Path, dataset_root: str | Path | None, repo_id: str | None, num_samples: int,
                   batch_size: int = 10):  # fmt: skip
    """Preprocessed batches of `num_samples` frames spread over the dataset (a local folder `dataset_root`, or
    the repo `repo_id` without one), each with its whole history."""
    import lerobot_policy_vla_ext  # noqa: F401  (registers our types before LeRobot reads the config)
    import torch
    from lerobot.configs import PreTrainedConfig

    kind = PreTrainedConfig.from_pretrained(policy_path).type
    if kind != "mvp":
        raise ValueError(f"{policy_path}: the attention analysis is for `mvp` checkpoints, not `{kind}`.")
    config, policy, preprocessor, _ = load_checkpoint(policy_path)
    dataset = open_dataset(repo_id, dataset_root, policy_config=config)
    check_dataset_fits(config, dataset, policy_path)
    reach = config.history_length * config.history_stride
    eligible = [i for i in range(len(dataset)) if int(dataset.hf_dataset[i]["frame_index"]) >= reach]
    if not eligible:
        raise ValueError(f"No frame of {dataset.root} has a full history of {reach} steps.")
    step = max(1, len(eligible) // num_samples)
    chosen = eligible[::step][:num_samples]
    batches = []
    for start in range(0, len(chosen), batch_size):
        items = [dataset[i] for i in chosen[start : start + batch_size]]
        batches.append(evaluation_inputs(preprocessor, torch.utils.data.default_collate(items)))
    return policy, batches


def main(argv: list[str] | None = None) -> int:
    return run_cli("lerobot-vla-attention", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = checkpoint_comparison_parser("lerobot-vla-attention", __doc__)
    parser.add_argument("--num-samples", type=int, default=20)
    parser.add_argument("--layers", choices=("all", "last"), default="all")
    add_json_output(parser, "the shares")
    args = parser.parse_args(argv)
    if args.num_samples < 1:
        parser.error(f"--num_samples must be >= 1, got {args.num_samples}")
    check_json_output(args.output)
    results = {}
    for role, path in resolve_comparison(args).items():  # keyed by the flag's value, as given
        policy, batches = sample_batches(path, args.dataset_root, args.repo_id, args.num_samples)
        results[getattr(args, f"{role}_path")] = attention_shares(policy, batches, args.layers)
    from lerobot_vla_ext.methods.memory import SEGMENT_NAMES

    names = [SEGMENT_NAMES[s] for s in reported_segments()]
    print("| checkpoint | " + " | ".join(names) + " |\n|---|" + "---:|" * len(names))
    for path, shares in results.items():
        print(f"| {path} | " + " | ".join(f"{100 * shares[n]:.1f} %" for n in names) + " |")
    if args.output:
        write_text_atomic(args.output, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
