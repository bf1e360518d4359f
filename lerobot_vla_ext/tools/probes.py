"""Layer-wise representation probes (SWOL paper, OpenReview qR2TjMZ10B, Sec. 2.2, appendix C.1-C.2).

How well do a VLA's perception-token features generalize at each layer?

- semantic probe (C.1): which task is this frame from? A query-decoder transformer (features projected to
  256, one learnable query token, 4 heads, FFN 256, dropout 0.1) and a linear classifier over the task
  labels; cross-entropy, Adam lr 1e-4; accuracy on held-out episodes.
- dynamics probe (C.2): which action links frames t and t + 1? The same decoder over the two frames'
  features concatenated along the tokens, a linear head regressing the action; MSE on held-out episodes.

Features come from `extract_features` (every layer's prefix stream of a pi0 / pi0.5 / GF-VLA / SWOL
checkpoint on a LeRobotDataset's frames, layer convention of `lerobot_vla_ext.backbones.vlm_layers`) and are cached as
safetensors so probes re-run without the model. Splits:

- "instruction" (the default, the paper's protocol): the semantic label is the task, the probe trains on
  episodes labelled with some of each task's paraphrased instructions and is tested on episodes of held-out
  paraphrases (`lerobot-vla-data metaworld --instructions-per-task n`), so no instruction text is seen on both
  sides and the language tokens alone cannot give the label away;
- "episode": by episode, stratified by task (one instruction per task: the label is in the instruction).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.tools.probe_config import ProbeConfig

PROBES = ("semantic", "dynamics")


class QueryDecoder(nn.Module):
    """One learnable query attends to the projected token features; a linear head reads it out."""

    def __init__(self, in_dim: int, out_dim: int, config: ProbeConfig):
        super().__init__()
        self.project = nn.Linear(in_dim, config.embed_dim)
        self.query = nn.Parameter(torch.randn(1, 1, config.embed_dim) * 0.02)
        layer = nn.TransformerDecoderLayer(
            config.embed_dim, config.num_heads, config.ffn_dim, config.dropout, batch_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, config.num_layers)
        self.head = nn.Linear(config.embed_dim, out_dim)

    def forward(self, tokens: Tensor, mask: Tensor) -> Tensor:
        """tokens (B, T, D) float, mask (B, T) True for real tokens -> (B, out_dim)."""
        memory = self.project(tokens)
        query = self.query.expand(tokens.shape[0], -1, -1)
        return self.head(self.decoder(query, memory, memory_key_padding_mask=~mask)[:, 0])


def episode_split(episode_index: Tensor, task_index: Tensor, test_fraction: float, seed: int) -> Tensor:
    """(N,) True for frames of test episodes: per task, `test_fraction` of its episodes (at least one when the
    task has two or more, none when it has one), chosen with `seed`."""
    rng = np.random.default_rng(seed)
    test_episodes: list[int] = []
    episodes = episode_index.numpy()
    for task in np.unique(task_index.numpy()):
        of_task = np.unique(episodes[task_index.numpy() == task])
        if len(of_task) < 2:
            continue
        count = min(len(of_task) - 1, max(1, round(test_fraction * len(of_task))))
        test_episodes += rng.choice(of_task, size=count, replace=False).tolist()
    return torch.from_numpy(np.isin(episodes, test_episodes))


def instruction_split(episode_index: Tensor, episodes: list[dict], held_out: int = 1) -> tuple[Tensor, Tensor]:
    """(test mask (N,), task labels (N,)) of frames, from a maker record's episodes ({"episode_index", "task",
    "instruction"}): test = episodes whose instruction is among each task's last `held_out` paraphrases."""
    by_episode = {e["episode_index"]: e for e in episodes}
    if any("instruction" not in e for e in episodes):
        raise ValueError(
            "The instruction split needs paraphrased instructions: make the dataset with "
            "`lerobot-vla-data metaworld --instructions-per-task 4` (or probe with --split episode)."
        )
    tasks = sorted({e["task"] for e in episodes})
    counts = {task: 1 + max(e["instruction"] for e in episodes if e["task"] == task) for task in tasks}
    if min(counts.values()) <= held_out:
        raise ValueError(f"Every task needs more than {held_out} instructions to hold some out; got {counts}.")
    frames = [by_episode[int(i)] for i in episode_index]
    test = torch.tensor([e["instruction"] >= counts[e["task"]] - held_out for e in frames])
    labels = torch.tensor([tasks.index(e["task"]) for e in frames])
    return test, labels


def strided_frames(frame_index: Tensor, stride: int) -> Tensor:
    """(N,) True for the frames a probe at `frame_stride` = `stride` needs: t = 0, k, 2k, ... of each episode and
    the t + 1 that pairs with each (every frame at stride 1)."""
    return frame_index % stride <= min(1, stride - 1)


def next_frame_pairs(episode_index: Tensor, frame_index: Tensor) -> tuple[Tensor, Tensor]:
    """Indices (i, j) of frames t and t + 1 of the same episode."""
    order = sorted(range(len(episode_index)), key=lambda k: (int(episode_index[k]), int(frame_index[k])))
    first, second = [], []
    for a, b in zip(order, order[1:], strict=False):
        if episode_index[a] == episode_index[b] and frame_index[b] == frame_index[a] + 1:
            first.append(a)
            second.append(b)
    return torch.tensor(first, dtype=torch.long), torch.tensor(second, dtype=torch.long)


def _fit(
    model: QueryDecoder,
    inputs: Tensor,
    mask: Tensor,
    targets: Tensor,
    train: Tensor,
    epochs: int,
    config: ProbeConfig,
    loss_fn,
) -> None:
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(config.seed)
    train_idx = train.nonzero().squeeze(-1)
    model.train()
    for _ in range(epochs):
        for batch in train_idx[torch.randperm(len(train_idx), generator=generator)].split(config.batch_size):
            loss = loss_fn(model(inputs[batch].float(), mask[batch]), targets[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()


@torch.no_grad()
def _predict(model: QueryDecoder, inputs: Tensor, mask: Tensor, index: Tensor, batch_size: int) -> Tensor:
    model.eval()
    return torch.cat([model(inputs[b].float(), mask[b]) for b in index.split(batch_size)])


def semantic_probe(features: Tensor, mask: Tensor, labels: Tensor, test: Tensor, config: ProbeConfig) -> dict:
    """Task classification accuracy (train, test) of one layer's features (N, T, D)."""
    torch.manual_seed(config.seed)
    classes = int(labels.max()) + 1
    model = QueryDecoder(features.shape[-1], classes, config)
    _fit(model, features, mask, labels, ~test, config.semantic_epochs, config, nn.functional.cross_entropy)
    result = {}
    for name, part in (("train", ~test), ("test", test)):
        index = part.nonzero().squeeze(-1)
        predicted = _predict(model, features, mask, index, config.batch_size).argmax(-1)
        result[f"{name}_accuracy"] = float((predicted == labels[index]).float().mean()) if len(index) else float("nan")
    return result


def dynamics_probe(
    features: Tensor, mask: Tensor, actions: Tensor, pairs: tuple[Tensor, Tensor], test: Tensor, config: ProbeConfig
) -> dict:
    """Action regression MSE (train, test) from the concatenated features of frames t and t + 1."""
    torch.manual_seed(config.seed)
    first, second = pairs
    inputs = torch.cat([features[first], features[second]], dim=1)  # (P, 2T, D)
    pair_mask = torch.cat([mask[first], mask[second]], dim=1)
    targets = actions[first].float()
    pair_test = test[first]
    model = QueryDecoder(features.shape[-1], targets.shape[-1], config)
    _fit(model, inputs, pair_mask, targets, ~pair_test, config.dynamics_epochs, config, nn.functional.mse_loss)
    result = {}
    for name, part in (("train", ~pair_test), ("test", pair_test)):
        index = part.nonzero().squeeze(-1)
        predicted = _predict(model, inputs, pair_mask, index, config.batch_size)
        result[f"{name}_mse"] = float(nn.functional.mse_loss(predicted, targets[index])) if len(index) else float("nan")
    return result


@torch.no_grad()
def prefix_layer_features(policy, batch: dict, layers: Iterable[int]) -> tuple[dict[int, Tensor], Tensor]:
    """Every requested layer's prefix stream (B, T, D) of a pi0 / pi0.5-family policy on a preprocessed batch,
    and the prefix pad mask (B, T). GF-VLA's features are its unenhanced ones (the a_0 pass)."""
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    wanted = sorted(set(layers))
    images, img_masks = policy._preprocess_images(batch)
    tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
    hidden, pad_masks, att_masks = policy.model.embed_prefix(images, img_masks, tokens, masks)
    mask_4d, position_ids = prefix_attention(pad_masks, att_masks)
    language_model = policy.model.paligemma_with_expert.paligemma.model.language_model
    out = {0: hidden} if 0 in wanted else {}
    for layer in range(1, max(wanted, default=0) + 1):  # one block at a time: layer l = output of block l
        hidden = run_vlm_layers(language_model, hidden, layer - 1, layer, mask_4d, position_ids)
        if layer in wanted:
            out[layer] = hidden
    return out, pad_masks
