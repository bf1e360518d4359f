"""Two gloo ranks run GateFlow on uneven slices of one batch; each saves its W and parameter gradients.

    python tests/helpers/gateflow_ranks.py OUT_DIR GATHER(0|1)

The test (tests/test_distributed.py) compares them with one process on the whole batch.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from safetensors.torch import save_file

from lerobot_vla_ext.methods.gateflow import GateFlow

SPLIT = (3, 1)  # rows of the batch on rank 0 and rank 1 (uneven: the gather pads)


def make_problem(seed: int = 0):
    """GateFlow (E's last layer random, so the gate receives gradients) and a 4-sample batch with padding."""
    torch.manual_seed(seed)
    gateflow = GateFlow(model_dim=16, action_dim=7, transport_dim=8, num_projections=6)
    torch.nn.init.normal_(gateflow.enhance[-1].weight)
    hidden, actions = torch.randn(sum(SPLIT), 6, 16), torch.randn(sum(SPLIT), 5, 7)
    hidden_mask = torch.ones(sum(SPLIT), 6, dtype=torch.bool)
    hidden_mask[0, 4:] = hidden_mask[3, 5:] = False
    action_mask = torch.ones(sum(SPLIT), 5, dtype=torch.bool)
    action_mask[1, 3:] = False
    readout = torch.randn(sum(SPLIT), 6, 16)  # loss = sum(H^ * readout): a sum over samples
    return gateflow, (hidden, actions, hidden_mask, action_mask), readout


def run(gateflow: GateFlow, inputs, readout, rows: slice, draw_seed: int):
    """One training forward on `rows`; returns W and the loss (draws seeded with `draw_seed`)."""
    torch.manual_seed(draw_seed)
    hidden, actions, hidden_mask, action_mask = (tensor[rows] for tensor in inputs)
    enhanced, telemetry = gateflow(hidden, actions, hidden_mask, action_mask, gamma=0.4)
    return telemetry["gateflow/wasserstein"], (enhanced * readout[rows]).sum()


def worker(rank: int, out_dir: str, gather: bool, init_file: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    gateflow, inputs, readout = make_problem()
    gateflow.gather_ranks = gather
    start = sum(SPLIT[:rank])
    w, loss = run(gateflow, inputs, readout, slice(start, start + SPLIT[rank]), draw_seed=100 + rank)
    loss.backward()
    tensors = {"wasserstein": w.reshape(1)}
    tensors.update({f"grad.{name}": p.grad for name, p in gateflow.named_parameters() if p.grad is not None})
    save_file(tensors, os.path.join(out_dir, f"rank{rank}.safetensors"))
    dist.barrier()  # neither rank tears its connections down while the other may still be receiving
    dist.destroy_process_group()


if __name__ == "__main__":
    out, gather = Path(sys.argv[1]), sys.argv[2] == "1"
    out.mkdir(parents=True, exist_ok=True)
    mp.spawn(worker, args=(str(out), gather, str(out / "init")), nprocs=2, join=True)
