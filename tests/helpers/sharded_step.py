"""One FSDP2 training step of a policy over gloo ranks on CPU, beside the same step in one process.

    torchrun --nproc_per_node=2 tests/helpers/sharded_step.py OUT_DIR <lerobot-train flags>

Each rank builds the policy as lerobot-train does (LeRobot's own `make_dataset`, `make_policy`,
`make_pre_post_processors` from the flags, e.g. a packaged preset through `--config_path`), takes the same
global batch (the dataset's first `--batch_size` x world-size samples, each rank's slice through its
preprocessor) and keeps its slice. Rank 0 also keeps an unsharded deep copy as the reference.

What of LeRobot's sharded path runs here (`lerobot_vla_ext.sharding.shard`): its wrap-unit resolution
(`lerobot.distributed.set_fsdp_wrap_modules`) onto the FSDP2 plugin LeRobot builds, accelerate's own FSDP2
preparation (`accelerate.utils.fsdp_utils.fsdp2_prepare_model`) and LeRobot's post-prepare protocol
(`finalize_sharded_policy`: the FSDP forward methods). What does not: `Accelerator(...)` itself, which refuses a
ParallelismConfig on CPU ("only compatible DistributedType.FSDP ... but got MULTI_CPU"); `ShardingState` carries
the plugin, LeRobot's device mesh and the process facts fsdp2_prepare_model reads.

Written to OUT_DIR by rank 0: sharded.safetensors and reference.safetensors, each with `loss`, `grad.<name>`,
`weight.<name>` (after one AdamW step) and `actions` (a chunk from `predict_action_chunk`), and units.json
(the wrap units: declared class names and the modules they became). Then the sharded run's checkpoints:
pretrained_model/ (LeRobot's `save_pretrained`, gathered), dcp/ (LeRobot's DCP model and optimizer shards),
loaded.safetensors (pretrained_model/ loaded in one process: its weights and the same chunk) and
resumed.safetensors (dcp/ read into a policy built afresh and sharded: its weights and AdamW first moments) and
moments.safetensors (the sharded run's own first moments).
"""



import copy
import json
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist

SEED = 1000  # each slice's forward draws (flow noise and time, diffusion steps) from SEED + its rank


def build(flags: list[str]):
    """(cfg, policy, (preprocessor, postprocessor), dataset) as lerobot-train builds them from `flags`."""
    from lerobot.configs import parser
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    built = {}

    @parser.wrap()
    def parse(cfg: TrainPipelineConfig):
        built["cfg"] = cfg

    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot-train's main() does before parsing
    sys.argv = ["lerobot-train", *flags]
    parse()
    cfg = built["cfg"]
    cfg.validate()
    torch.manual_seed(cfg.seed or 0)
    dataset = make_dataset(cfg)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta)
    processors = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    return cfg, policy, processors, dataset


def rank_slices(dataset, preprocessor, per_rank: int) -> list[dict]:
    """Every rank's preprocessed slice of the global batch (samples rank * per_rank ...), on every rank.

    Each rank preprocesses its own slice, as lerobot-train does in its loop (MVP's SO(3) augmentation draws each
    rank's rotations by its rank), and the slices are then gathered, so the reference sees exactly those.
    """
    rank, world = dist.get_rank(), dist.get_world_size()
    samples = [dataset[i] for i in range(rank * per_rank, (rank + 1) * per_rank)]
    torch.manual_seed(SEED - 1)
    own = preprocessor(torch.utils.data.default_collate(samples))
    slices: list[dict] = [{} for _ in range(world)]
    dist.all_gather_object(slices, own)
    return slices


def step(policy, optimizer, slices: list[dict], ranks: list[int]) -> torch.Tensor:
    """Mean of the slices' losses (each slice's draws seeded by its rank), backward; returns the loss."""
    policy.train()
    losses = []
    for rank, batch in zip(ranks, slices, strict=True):
        torch.manual_seed(SEED + rank)
        losses.append(policy(batch)[0])  # __call__, as lerobot-train: FSDP2 gathers in its hooks
    loss = torch.stack(losses).mean()
    loss.backward()
    return loss.detach()


def current_frame(batch: dict, config) -> dict:
    """The observation at t of a training batch (its last frame where the config loads past frames too)."""
    if not config.observation_delta_indices:
        return batch
    frames = len(config.observation_delta_indices)
    return {k: v[:, -1] if k.startswith("observation.") and isinstance(v, torch.Tensor) and v.ndim > 2
            and v.shape[1] == frames and "language" not in k else v for k, v in batch.items()}  # fmt: skip


def chunk(policy, batch: dict) -> torch.Tensor:
    policy.eval()
    policy.reset()
    torch.manual_seed(SEED + 99)
    with torch.no_grad():
        return policy.predict_action_chunk(batch)


def full(tensor: torch.Tensor) -> torch.Tensor:
    from torch.distributed.tensor import DTensor

    return (tensor.full_tensor() if isinstance(tensor, DTensor) else tensor).detach().clone()


def main() -> None:
    from safetensors.torch import save_file

    from lerobot_vla_ext.sharding import ShardingState, shard

    out, flags = Path(sys.argv[1]), sys.argv[2:]
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    flags = [*flags, f"--parallelism.dp_shard={world}"]
    cfg, policy, processors, dataset = build(flags)
    slices = rank_slices(dataset, processors[0], cfg.batch_size)
    reference = copy.deepcopy(policy) if rank == 0 else None

    # 1. sharded: LeRobot's wrap-unit resolution, accelerate's FSDP2 preparation, LeRobot's finalization
    accelerator = ShardingState(cfg.parallelism, cfg.accelerator, "cpu")
    policy = shard(policy, accelerator)
    declared = list(accelerator.state.fsdp_plugin.transformer_cls_names_to_wrap or [])
    from torch.distributed.fsdp import FSDPModule

    units = [name for name, module in policy.named_modules() if isinstance(module, FSDPModule) and name]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    local = step(policy, optimizer, [slices[rank]], [rank])
    dist.all_reduce(local, op=dist.ReduceOp.AVG)
    sharded = {"loss": local.reshape(1)}
    sharded.update({f"grad.{n}": full(p.grad) for n, p in policy.named_parameters() if p.grad is not None})
    optimizer.step()
    sharded.update({f"weight.{n}": full(p) for n, p in policy.named_parameters()})
    observation = current_frame(slices[0], cfg.policy)

    # 2. the same step in one process on the global batch (rank 0)
    if rank == 0:
        reference_optimizer = torch.optim.AdamW(reference.parameters(), lr=1e-3)
        expected = {"loss": step(reference, reference_optimizer, slices, list(range(world))).reshape(1)}
        expected.update({f"grad.{n}": p.grad.detach().clone() for n, p in reference.named_parameters()
                         if p.grad is not None})  # fmt: skip
        reference_optimizer.step()
        expected.update({f"weight.{n}": p.detach().clone() for n, p in reference.named_parameters()})
        expected["actions"] = chunk(reference, observation)
        out.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in expected.items()}, out / "reference.safetensors")
        trainable = [n for n, p in reference.named_parameters() if p.requires_grad]
        (out / "units.json").write_text(json.dumps({"declared": declared, "units": units, "trainable": trainable},
                                                   indent=1))  # fmt: skip

    # 3. the sharded run's checkpoints: LeRobot's gathered `pretrained_model/` (every rank gathers, the main
    #    process writes) and its DCP resume channel (model and optimizer shards), read back into a policy built
    #    afresh (other weights) and sharded the same way, with a fresh AdamW
    from lerobot.distributed.checkpoint import (
        load_sharded_model,
        load_sharded_optimizer,
        save_sharded_model,
        save_sharded_optimizer,
    )
    from lerobot.policies.factory import get_policy_class, make_policy

    saved = out / "pretrained_model"
    policy.save_pretrained(saved)
    if rank == 0:  # as lerobot-train: the main process writes the processors
        for processor in processors:
            processor.save_pretrained(saved)
    save_sharded_model(accelerator, policy, out / "dcp")
    save_sharded_optimizer(accelerator, optimizer, policy, out / "dcp")
    moments = {f"exp_avg.{n}": full(optimizer.state[p]["exp_avg"]) for n, p in policy.named_parameters()
               if p in optimizer.state}  # fmt: skip
    torch.manual_seed(12345)
    fresh = shard(make_policy(cfg=cfg.policy, ds_meta=dataset.meta), accelerator)
    fresh_optimizer = torch.optim.AdamW(fresh.parameters(), lr=1e-3)
    load_sharded_model(accelerator, fresh, out / "dcp")
    load_sharded_optimizer(accelerator, fresh_optimizer, fresh, out / "dcp")
    resumed = {f"weight.{n}": full(p) for n, p in fresh.named_parameters()}
    resumed.update({f"exp_avg.{n}": full(fresh_optimizer.state[p]["exp_avg"]) for n, p in fresh.named_parameters()
                    if p in fresh_optimizer.state})  # fmt: skip

    # 4. a chunk from the sharded policy (last: FSDP2 keeps the root's parameters gathered after a forward without
    #    backward, so the optimizer's sharded ones are not the module's until the next training step)
    sharded["actions"] = chunk(policy, observation)
    if rank == 0:
        save_file({k: v.contiguous() for k, v in sharded.items()}, out / "sharded.safetensors")
        loaded = get_policy_class(cfg.policy.type).from_pretrained(saved)  # one process, from the files
        in_one_process = {f"weight.{n}": p.detach().clone() for n, p in loaded.named_parameters()}
        in_one_process["actions"] = chunk(loaded, observation)
        save_file({k: v.contiguous() for k, v in in_one_process.items()}, out / "loaded.safetensors")
        save_file(resumed, out / "resumed.safetensors")
        save_file(moments, out / "moments.safetensors")
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
