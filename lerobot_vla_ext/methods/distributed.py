"""Data-parallel helpers (torch.distributed): rank queries and the collectives GateFlow's batch gate uses.

All are no-ops without an initialized process group of more than one rank.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.distributed.nn.functional as dist_fn
from torch import nn


def data_parallel_rank() -> tuple[int, int]:
    """(rank, world size) of the initialized torch.distributed process group; (0, 1) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


_GATHER_GROUPS: dict = {}


def _gather_group():
    """A process group of its own for GateFlow's collectives, so that its all_gather (and the all_to_all of its
    backward) are never matched against DDP's gradient all-reduces on the default group. Created at the first
    gathering call, which every rank reaches in the same training step."""
    world = dist.group.WORLD
    if world not in _GATHER_GROUPS:
        _GATHER_GROUPS[world] = dist.new_group(backend=dist.get_backend())
    return _GATHER_GROUPS[world]


def broadcast_from_rank0(tensor: torch.Tensor) -> torch.Tensor:
    """Rank 0's value of `tensor` on every rank (unchanged without an initialized multi-rank process group)."""
    if is_distributed():
        tensor = tensor.contiguous()
        dist.broadcast(tensor, src=0, group=_gather_group())
    return tensor


def gather_point_sets(
    x: torch.Tensor, x_mask: torch.Tensor, y: torch.Tensor, y_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every rank's point sets x (B_r, T_r, d), y (B_r, L_r, d) and masks concatenated along the batch.

    Ranks may hold different B_r (an epoch's last batch), T_r and L_r; all are padded to the largest with
    masked points. x and y travel in one differentiable all_gather (`torch.distributed.nn.functional`), so
    backward runs one collective per call, in the same order on every rank, and each rank's points receive
    the gradients that every rank's loss sends them. Unchanged without a multi-rank process group.
    """
    if not is_distributed():
        return x, x_mask, y, y_mask
    group = _gather_group()
    sizes = torch.tensor([x.shape[0], x.shape[1], y.shape[1]], device=x.device)
    all_sizes = [torch.empty_like(sizes) for _ in range(dist.get_world_size())]
    dist.all_gather(all_sizes, sizes, group=group)
    batch, x_len, y_len = (int(v) for v in torch.stack(all_sizes).amax(0))
    pad_b = batch - x.shape[0]
    x = nn.functional.pad(x, (0, 0, 0, x_len - x.shape[1], 0, pad_b))
    y = nn.functional.pad(y, (0, 0, 0, y_len - y.shape[1], 0, pad_b))
    mask = torch.cat(
        [
            nn.functional.pad(x_mask, (0, x_len - x_mask.shape[1], 0, pad_b), value=False),
            nn.functional.pad(y_mask, (0, y_len - y_mask.shape[1], 0, pad_b), value=False),
        ],
        dim=1,
    ).contiguous()
    masks = [torch.empty_like(mask) for _ in all_sizes]
    dist.all_gather(masks, mask, group=group)
    points = torch.cat(dist_fn.all_gather(torch.cat([x, y], dim=1), group=group), dim=0)
    mask = torch.cat(masks, dim=0)
    return points[:, :x_len], mask[:, :x_len], points[:, x_len:], mask[:, x_len:]
