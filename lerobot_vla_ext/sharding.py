"""FSDP2 wrap units resolved from a built model, and declared where LeRobot 0.7 reads them.

LeRobot's sharded path (`--parallelism.dp_shard`) asks the policy's class for `_fsdp_wrap_modules`, class names
that accelerate then looks up in the built model (`get_module_class_from_name`) and shards one unit per
instance; a name the model lacks is a hard error ("Could not find the transformer layer class ..."). Types whose
backbones are chosen by name (`vla_ext_oft`, `swol_oft`, `mvp`: DINOv2 with or without registers, SigLIP, a
CNN, any causal LM) build different block classes per config, so their units are resolved from the built model:

- `repeated_blocks(model)`: the classes transformers declares unsplittable (`_no_split_modules` of each
  transformers model inside) whose instances are the items of a layer list, i.e. the repeated blocks of each
  tower and LM (embeddings and pooling heads are declared too but are one-off modules, left to the root);
- `declare_wrap_units(policy, names)`: the names as the class attribute LeRobot reads, on a subclass made for
  those names (cached: every policy built with the same backbones shares one), since LeRobot reads the class
  (`lerobot.distributed.set_fsdp_wrap_modules`: `getattr(type(policy), "_fsdp_wrap_modules")`), not the
  instance. The subclass has the policy class's name, module and behaviour; only the declaration differs.

`shard(policy, ...)` prepares a policy as `lerobot-train --parallelism.dp_shard=N` does, for scripts that shard
outside lerobot-train (benchmarks/gpu_types.py --sharded, tests): LeRobot's wrap-unit resolution onto the FSDP2
plugin LeRobot builds, accelerate's own `fsdp2_prepare_model`, LeRobot's `finalize_sharded_policy`. It hands
accelerate a `ShardingState` instead of an `Accelerator`, which refuses a ParallelismConfig on a CPU; on GPUs
the two prepare the same units. `save_weights` is LeRobot's save, safe for gathered views (below).
"""

from __future__ import annotations

import torch
from torch import nn

_UNIT_CLASSES: dict[tuple[type, tuple[str, ...]], type] = {}


def repeated_blocks(model: nn.Module) -> list[str]:
    """Class names of the repeated blocks of every transformers model inside `model` (module docstring), in the
    order they first appear."""
    declared: set[str] = set()
    for module in model.modules():
        declared.update(getattr(module, "_no_split_modules", None) or ())
    names: dict[str, None] = {}
    for module in model.modules():
        if isinstance(module, nn.ModuleList):
            names.update((type(item).__name__, None) for item in module if type(item).__name__ in declared)
    return list(names)


def declare_wrap_units(policy: nn.Module, names: list[str]) -> None:
    """Make `type(policy)._fsdp_wrap_modules` equal `names` for this policy (module docstring)."""
    base = type(policy)
    base = getattr(base, "_wrap_units_of", base)  # re-declaring: from the policy class itself
    key = (base, tuple(names))
    if key not in _UNIT_CLASSES:
        attributes = {"_fsdp_wrap_modules": list(names), "_wrap_units_of": base, "__module__": base.__module__,
                      "__qualname__": base.__qualname__, "__doc__": base.__doc__}  # fmt: skip
        _UNIT_CLASSES[key] = type(base.__name__, (base,), attributes)
    policy.__class__ = _UNIT_CLASSES[key]


class ShardingState:
    """What `fsdp2_prepare_model`, `set_fsdp_wrap_modules` and LeRobot's DCP helpers read from an `Accelerator`:
    the FSDP2 plugin LeRobot builds from `accelerator_config` (an `AcceleratorConfig`), the device mesh of the
    resolved `parallelism` (a `ParallelismConfig`), and the process facts. Needs an initialized process group."""

    def __init__(self, parallelism, accelerator_config, device: str = "cpu"):
        import torch.distributed as dist
        from accelerate import PartialState
        from lerobot.configs.accelerator import _accelerate_parallelism_config

        PartialState(cpu=device == "cpu")  # accelerate's process state (its logging and checkpoint helpers)
        world, rank = dist.get_world_size(), dist.get_rank()
        parallelism.resolve(world)
        self.state = type("State", (), {"fsdp_plugin": accelerator_config.fsdp.build_plugin()})()
        self.parallelism_config = _accelerate_parallelism_config(parallelism)  # LeRobot's translation
        self.torch_device_mesh = self.parallelism_config.build_device_mesh(torch.device(device).type)
        self.mixed_precision = accelerator_config.mixed_precision
        self.device = torch.device(device)
        self.is_main_process, self.process_index, self.num_processes = rank == 0, rank, world
        self.parallelism = parallelism

    def wait_for_everyone(self) -> None:
        import torch.distributed as dist

        dist.barrier()


def shard(policy: nn.Module, sharding: ShardingState) -> nn.Module:
    """`policy` prepared as lerobot-train prepares it for a sharded run (module docstring); returns the sharded
    policy (the same object, FSDP2 swaps its class)."""
    from accelerate.utils.fsdp_utils import fsdp2_prepare_model
    from lerobot.distributed import finalize_sharded_policy, set_fsdp_wrap_modules
    from lerobot.distributed.parallel_dims import ParallelDims

    set_fsdp_wrap_modules(sharding, policy)
    policy = fsdp2_prepare_model(sharding, policy)
    dims = ParallelDims.from_config(sharding.parallelism, sharding.num_processes, sharding.device.type)
    finalize_sharded_policy(policy, dims)
    return policy


def _owns_its_storage(tensor: torch.Tensor) -> bool:
    return tensor.untyped_storage().nbytes() == tensor.numel() * tensor.element_size()


def save_weights(policy: nn.Module, save_directory) -> None:
    """LeRobot 0.7.1's `PreTrainedPolicy._save_pretrained` (lerobot/policies/pretrained.py: gather the full state
    dict, collectively when sharded; the main process writes config.json and the weights), with one difference:
    a gathered tensor that is a view into a larger buffer is copied into storage of its own first.

    FSDP2 shards a parameter along dim 0 with padding; gathering one whose dim 0 is not a multiple of the shard
    count (DINOv2's `cls_token`, (1, 1, D), over 2 ranks) gives a view of the padded buffer, which safetensors
    refuses ("None is covering the entire storage"). Tied weights cover their storage and are left shared.
    """
    from huggingface_hub import save_torch_state_dict
    from lerobot.distributed import full_model_state_dict, is_main_process

    model = policy.module if hasattr(policy, "module") else policy
    state_dict = full_model_state_dict(model)  # collective when sharded; {} off the main rank
    if not state_dict or not is_main_process():
        return
    state_dict = {name: t if _owns_its_storage(t) else t.clone() for name, t in state_dict.items()}
    policy.config._save_pretrained(save_directory)
    save_torch_state_dict(state_dict, str(save_directory), max_shard_size=policy._max_shard_size)
