"""Every policy type at its paper size on one CUDA GPU: training step time, action-chunk latency, peak memory.

    python benchmarks/gpu_types.py --output benchmarks/results/gpu_types/<card>.json      # one CUDA GPU, < 8 min
    python benchmarks/gpu_types.py --size tiny --device cpu --output /tmp/gpu_types.json  # the same path, tiny
    torchrun --nproc_per_node=N benchmarks/gpu_types.py --sharded --output .../<card>_fsdp<N>.json   # N GPUs, FSDP2

Random weights (nothing is downloaded: the backbones are built from their transformers configs, the prompt
uses the offline byte tokenizer) in bfloat16, trained under bfloat16 autocast as `--accelerator.mixed_precision
=bf16` does. Each type is fed by its own LeRobot pre-processor from one synthetic LeRobot dataset (224 px, one
camera, 8-D state, 7-D actions), so every type sees the batch keys it reads (SWOL's future frame, MVP's history,
pi0-FAST's action tokens, from a FAST tokenizer fitted on that dataset). Per type: build seconds, parameters
(all, trainable), the median of `--steps` training steps (forward, backward, AdamW; one warm-up step first),
the median of `--calls` `predict_action_chunk` calls on one observation (one warm-up call), the peak CUDA memory
of the type (reset before it is built), and each method's ratio to its base type (swol_pi0 / vla_ext_pi0, ...),
both measured in this one run on the same card. The results are written after every type (atomically), so a
run cut short keeps what it measured; types past `--budget-s` are listed as not run. Paper sizes: pi0 / pi0.5 /
pi0-FAST on PaliGemma (Gemma 2B, SigLIP so400m/14 at 224 px) with the 300M expert, gradient checkpointing as
the paper configs; OFT and MVP on DINOv2-L/14 with registers + SigLIP so400m/14 + Llama-2-7B (OFT with its
LoRA rank 32, MVP with a DiT-B head). Batch `--batch-size` (default 8).

`--sharded` (under torchrun): every rank builds the type, which is then sharded over all ranks as
`lerobot-train --parallelism.dp_shard=N` shards it (`lerobot_vla_ext.sharding.shard`: LeRobot's wrap units,
accelerate's FSDP2 preparation) under bf16 mixed precision (fp32 master weights, bf16 compute, fp32 gradient
reduction); `--batch-size` is per rank, the times are rank 0's, the peak memory the
largest rank's, and rank 0 writes the file. On a CPU it runs over gloo (`--size tiny --device cpu`: the path).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from paper_size import DINOV2_L_REG, LLAMA_2_7B, SIGLIP_SO400M  # noqa: E402

from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER  # noqa: E402
from lerobot_vla_ext.io import write_text_atomic  # noqa: E402

BASES = {"gf_vla": "vla_ext_pi05", "swol_pi05": "vla_ext_pi05", "swol_pi0": "vla_ext_pi0",
         "swol_pi0fast": "vla_ext_pi0fast", "swol_oft": "vla_ext_oft"}  # fmt: skip
TYPES = ["vla_ext_pi0", "swol_pi0", "vla_ext_pi05", "gf_vla", "swol_pi05", "vla_ext_pi0fast", "swol_pi0fast",
         "vla_ext_oft", "swol_oft", "mvp"]  # fmt: skip
HUB_NAMES = {"facebook/dinov2-with-registers-large": DINOV2_L_REG, "google/siglip-so400m-patch14-224": SIGLIP_SO400M,
             "meta-llama/Llama-2-7b-hf": LLAMA_2_7B}  # fmt: skip
CHUNK = {"paper": 10, "tiny": 4}
IMAGE = {"paper": 224, "tiny": 32}


def type_options(policy_type: str, size: str, fast_tokenizer: Path, device: str = "cpu") -> dict:
    """The config fields of `policy_type` at `size` (beyond the features, which come from the dataset)."""
    chunk = CHUNK[size]
    common = dict(device=device, push_to_hub=False, chunk_size=chunk, n_action_steps=chunk)
    swol = dict(swol_target_layer=1) if size == "tiny" and policy_type.startswith("swol_") else {}
    if policy_type in ("vla_ext_pi0", "swol_pi0", "vla_ext_pi05", "gf_vla", "swol_pi05"):
        sizes = (
            dict(paligemma_size="gemma_tiny", action_expert_size="gemma_tiny_expert", vision_variant="siglip_tiny")
            if size == "tiny"
            else {}
        )  # fmt: skip  (paper: LeRobot's gemma_2b + gemma_300m, SigLIP so400m)
        res = IMAGE[size]
        return dict(common, **sizes, **swol, text_tokenizer_name=BYTE_TOKENIZER, image_resolution=(res, res),
                    dtype=torch.bfloat16, gradient_checkpointing=size == "paper", num_inference_steps=10)  # fmt: skip
    if policy_type in ("vla_ext_pi0fast", "swol_pi0fast"):
        sizes = dict(paligemma_size="gemma_tiny", vision_variant="siglip_tiny") if size == "tiny" else {}
        res = IMAGE[size]
        return dict(common, **sizes, **swol, text_tokenizer_name=f"{BYTE_TOKENIZER}-fast", image_resolution=(res, res),
                    action_tokenizer_name=str(fast_tokenizer), dtype=torch.bfloat16, max_action_tokens=48,
                    max_decoding_steps=48, gradient_checkpointing=size == "paper")  # fmt: skip
    backbones = (dict(vision_backbones=("dinov2_tiny", "siglip_vision_tiny"), language_model="llama_mini",
                      vision_image_size=None) if size == "tiny" else dict(backbone_configs=HUB_NAMES))  # fmt: skip
    if policy_type in ("vla_ext_oft", "swol_oft"):
        lora = {"lora_rank": 4} if size == "tiny" else {}  # paper: OFT's rank 32 (the config's default)
        return dict(common, **backbones, **swol, **lora, tokenizer_name=BYTE_TOKENIZER)
    if policy_type == "mvp":
        if size == "tiny":
            backbones = dict(vision_backbones=("cnn_tiny",), language_model="llama_tiny", vision_image_size=None,
                             dit_width=32, dit_depth=1, dit_heads=4, history_length=4)  # fmt: skip
        return dict(
            common, **backbones, tokenizer_name=BYTE_TOKENIZER, n_action_steps=1, action_layout="xyz_rotvec_gripper"
        )  # the synthetic dataset's actions
    raise ValueError(f"--types: unknown type {policy_type!r}; valid: {TYPES}")


def make_dataset(root: Path, size: str):
    from lerobot_vla_ext.data.synthetic import SyntheticMakerConfig, make_synthetic_dataset

    return make_synthetic_dataset(SyntheticMakerConfig(root=root, num_episodes=4, min_length=24, max_length=32,
                                                       image_height=IMAGE[size], image_width=IMAGE[size]))  # fmt: skip


def fit_fast_tokenizer(dataset, folder: Path, chunk: int) -> Path:
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main as fit

    if fit([f"--dataset.root={dataset.root}", f"--chunk_size={chunk}", "--vocab_size=1024", f"--output_dir={folder}"]):
        raise RuntimeError("fitting the FAST tokenizer failed")
    return folder


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def measure(policy_type: str, args, dataset, fast_tokenizer: Path) -> dict:
    import lerobot_policy_vla_ext  # noqa: F401  (registers the types)
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    device = torch.device(args.device)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    config = make_policy_config(policy_type, **type_options(policy_type, args.size, fast_tokenizer, device.type))
    started = time.perf_counter()
    torch.manual_seed(0)
    with torch.device(device):  # random weights initialised where they live (a 7B model on a CPU takes minutes)
        policy = make_policy(config, ds_meta=dataset.meta)
    if not hasattr(config, "dtype"):  # OFT / MVP: bf16 weights (the pi types cast themselves, by `dtype`)
        policy.to(torch.bfloat16)
    policy.to(device)
    if args.sharded:  # as `--parallelism.dp_shard=-1 --accelerator.mixed_precision=bf16`: fp32 master weights
        from lerobot.configs.accelerator import AcceleratorConfig, FSDPConfig, MixedPrecisionPolicyConfig
        from lerobot.configs.parallelism import ParallelismConfig

        from lerobot_vla_ext.sharding import ShardingState, shard

        bf16 = MixedPrecisionPolicyConfig(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
        accelerator = AcceleratorConfig(mixed_precision="bf16", fsdp=FSDPConfig(mixed_precision_policy=bf16))
        policy = shard(policy, ShardingState(ParallelismConfig(dp_shard=-1), accelerator, args.device))
    synchronize(device)
    build_s = time.perf_counter() - started
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    delta = resolve_delta_timestamps(config, dataset.meta)
    frames = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(frames, batch_size=args.batch_size, shuffle=True, drop_last=True,
                                         generator=torch.Generator().manual_seed(rank()))  # fmt: skip
    batches = iter(loader)
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    autocast = torch.autocast(device_type=device.type, dtype=torch.bfloat16)

    def step() -> float:
        nonlocal batches
        try:
            raw = next(batches)
        except StopIteration:
            batches = iter(loader)
            raw = next(batches)
        batch = to_device(preprocessor(raw), device)
        synchronize(device)
        start = time.perf_counter()
        with autocast:
            loss, _ = policy(batch)  # __call__, as lerobot-train: FSDP2 gathers in its hooks
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        synchronize(device)
        if not math.isfinite(value := loss.item()):
            raise FloatingPointError(f"{policy_type}: loss {value}")
        return time.perf_counter() - start

    policy.train()
    step()  # warm-up
    train = [step() for _ in range(args.steps)]
    optimizer.state.clear()  # AdamW's moments freed before the chunk calls
    policy.eval()
    policy.reset()
    frame = next(iter(torch.utils.data.DataLoader(dataset, batch_size=1)))  # one frame, as an env gives it
    observation = {k: v for k, v in to_device(preprocessor(frame), device).items()
                   if isinstance(v, torch.Tensor) and not k.startswith("action")}  # fmt: skip

    def chunk() -> float:
        synchronize(device)
        start = time.perf_counter()
        with torch.no_grad(), autocast:
            actions = policy.predict_action_chunk(observation)
        synchronize(device)
        if not torch.isfinite(actions).all():
            raise FloatingPointError(f"{policy_type}: non-finite actions")
        return time.perf_counter() - start

    logging.disable(logging.WARNING)  # random pi0-FAST weights decode invalid FAST strings (LeRobot warns)
    try:
        chunk()  # warm-up
        chunks = [chunk() for _ in range(args.calls)]
    finally:
        logging.disable(logging.NOTSET)
    result = dict(
        build_s=round(build_s, 2),
        parameters=sum(p.numel() for p in policy.parameters()),
        trainable=sum(p.numel() for p in policy.parameters() if p.requires_grad),
        train_step_s=statistics.median(train),
        train_steps_s=train,
        chunk_s=statistics.median(chunks),
        chunk_calls_s=chunks,
        peak_memory_gib=round(peak_memory(device) / 2**30, 2) if device.type == "cuda" else None,
    )
    return result


def past_budget(local: bool) -> bool:
    """Rank 0's decision, on every rank (ranks of a sharded run must start the same types)."""
    import torch.distributed as dist

    if not dist.is_initialized():
        return local
    decision = [local]
    dist.broadcast_object_list(decision, src=0)
    return decision[0]


def rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_initialized() else 0


def peak_memory(device: torch.device) -> int:
    """The largest rank's peak CUDA memory (this process's when not distributed)."""
    import torch.distributed as dist

    peak = torch.tensor(torch.cuda.max_memory_allocated(device), device=device)
    if dist.is_initialized():
        dist.all_reduce(peak, op=dist.ReduceOp.MAX)
    return int(peak)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     allow_abbrev=False)  # fmt: skip
    parser.add_argument("--output", type=Path, required=True, help="the JSON file written (after every type)")
    parser.add_argument("--size", choices=sorted(CHUNK), default="paper")
    parser.add_argument("--device", default="cuda", help="cuda (the measurement) or cpu (with --size tiny)")
    parser.add_argument("--types", default=",".join(TYPES), help="comma-separated, from: " + ",".join(TYPES))
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3, help="timed training steps per type (after one warm-up)")
    parser.add_argument("--calls", type=int, default=3, help="timed chunk calls per type (after one warm-up)")
    parser.add_argument("--budget-s", type=float, default=420.0, help="types not started by then are not run")
    parser.add_argument("--sharded", action="store_true", help="FSDP2 over the torchrun ranks (docstring)")
    args = parser.parse_args(argv)
    types = args.types.split(",")
    unknown = [t for t in types if t not in TYPES]
    if unknown:
        parser.error(f"--types: unknown {unknown}; valid: {','.join(TYPES)}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device={args.device}: no CUDA device here; use --size tiny --device cpu to check the path")
    for name in ("batch_size", "steps", "calls"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    if args.sharded:
        import torch.distributed as dist

        if "WORLD_SIZE" not in os.environ:
            parser.error("--sharded: launch with torchrun --nproc_per_node=N (no WORLD_SIZE in the environment)")
        if args.device.startswith("cuda"):
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
            args.device = f"cuda:{torch.cuda.current_device()}"
        dist.init_process_group("nccl" if args.device.startswith("cuda") else "gloo")
    device = torch.device(args.device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    world = int(os.environ.get("WORLD_SIZE", 1)) if args.sharded else 1
    report = dict(device=card, size=args.size, batch_size=args.batch_size, torch=torch.__version__,
                  sharded=args.sharded, world_size=world, types={})  # fmt: skip
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        dataset = make_dataset(Path(tmp) / "data", args.size)
        fast = fit_fast_tokenizer(dataset, Path(tmp) / "fast", CHUNK[args.size])
        for policy_type in types:
            if past_budget(time.monotonic() - started > args.budget_s):
                report["types"][policy_type] = {"not_run": f"past --budget-s={args.budget_s}"}
            else:
                print(f"{policy_type} ...", flush=True)
                try:
                    report["types"][policy_type] = measure(policy_type, args, dataset, fast)
                except torch.OutOfMemoryError as error:  # recorded, and the next type still runs
                    report["types"][policy_type] = {"error": f"out of memory: {str(error).splitlines()[0]}"}
                print(f"  {report['types'][policy_type]}", flush=True)
            for name, base in BASES.items():
                ours, theirs = report["types"].get(name, {}), report["types"].get(base, {})
                if "train_step_s" in ours and "train_step_s" in theirs:
                    ours["train_step_ratio"] = ours["train_step_s"] / theirs["train_step_s"]
                    ours["chunk_ratio"] = ours["chunk_s"] / theirs["chunk_s"]
            report["wall_s"] = round(time.monotonic() - started, 1)
            if rank() == 0:
                args.output.parent.mkdir(parents=True, exist_ok=True)
                write_text_atomic(args.output, json.dumps(report, indent=2) + "\n")
    if args.sharded:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
