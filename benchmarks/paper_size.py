"""The three methods' overheads measured at the papers' sizes on this CPU, with random weights (issue 23).

Each part runs in its own process (`--part NAME`) and writes `<results-dir>/<part>.json` (every round's
seconds per case, their medians, the process's peak RSS, wall time, the load average when it started);
`--report` assembles what is there into the markdown table. A part already measured is not measured again
unless `--force`, so the parts can be run in different sessions. Inside a part the cases are measured side by
side (interleaved rounds, fresh random order each round). fp32 throughout: this CPU has no bf16 matmul units
(a bf16 matmul runs at well under 1 % of the fp32 rate here).

- `gf`: GF-VLA vs PI05 `predict_action_chunk` at LeRobot's pi0.5 size (gemma_2b + gemma_300m, SigLIP
  so400m/14 at 224 px), 2 cameras, 200 prompt tokens (pi0.5's `tokenizer_max_length`; 40 of them real, the
  rest padding, which LeRobot computes too), chunk 10 and N = 2
  refinements (configs/gf_vla_libero.json), 10 Euler steps, batch 1. PI05 is LeRobot's `sample_actions` run
  on the same model object (no gate, no refinement), so both hold the very same weights. The weight EMA
  (LeRobot's `--ema`, a trainer-side float32 copy of the weights) is not part of the policy, so neither arm has it.
- `gf_train`: GF-VLA vs PI05 training step at the same size and batch, forward + backward with gradient
  checkpointing (configs/gf_vla_libero.json), the gate at full gamma (after the warmup); memory as `swol`.
- `swol`: SWOL-on-pi0 vs pi0 training step at pi0's size (same backbones, chunk 10, target layer 9 of 18,
  MLP predictor, pi0's 48 prompt tokens; configs/swol_pi0_paper.json, which trains with gradient
  checkpointing, as here), batch 1:
  forward + backward. The base is LeRobot's pi0 `forward` on the same object. The optimizer step is left out:
  the weights, gradients and AdamW state of 2.7 B fp32 parameters (11 + 11 + 22 GB) do not fit in this
  machine's 24 GB, so gradients are dropped as soon as they are accumulated (a post-accumulate hook), and the
  18 Gemma-2B layers share one layer's weights (see `tie_layers`): the computation is the untied model's.
- `mvp`: MVP `select_action` re-planning every step (n_action_steps = 1) with K = 0, 8, 128 past steps at
  CogACT's size: DINOv2-L/14 with registers + SigLIP so400m/14 at 224 px, Llama-2-7B's shape, DiT-B, one
  camera, pooling 2 x 2 and chunk 16 (configs/mvp_finetune_paper.json), DDIM 10 steps with CFG. The 32 Llama
  layers share one layer's weights (the untied LM needs 27 GB in fp32); the memory is full (K pooled frames
  and actions pushed before timing), and each timed call encodes its frame, re-plans and pushes one step.

`tie_layers` keeps the computation exact: every layer runs its own matmuls on its own activations; only the
weight storage is shared. The shared layer (0.4-0.8 GB) is far larger than this CPU's 32 MB L3 cache, so
every layer still streams its weights from memory, as the untied model does.

    python benchmarks/paper_size.py --part gf
    python benchmarks/paper_size.py --part gf_train
    python benchmarks/paper_size.py --part swol
    python benchmarks/paper_size.py --part mvp
    python benchmarks/paper_size.py --report --output benchmarks/results/paper_size.md
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import statistics
import sys
import time
import types
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import interleaved, machine_line, medians, publish, ratio_cell  # noqa: E402

from lerobot_vla_ext.io import write_text_atomic  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "paper_size"
STATE, ACTION = 8, 7
CAMERAS = ("observation.images.image", "observation.images.wrist_image")


def pi_features(cameras=CAMERAS, size: int = 224) -> dict:
    from lerobot.configs import FeatureType, PolicyFeature

    return dict(
        input_features={
            **{camera: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for camera in cameras},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
    )


def pi_batch(chunk: int, prompt: int, future: bool = False, real_tokens: int = 40) -> dict:
    """A preprocessed batch of one sample: 2 camera frames, state, a `prompt`-token prompt (the config's
    tokenizer_max_length) of which `real_tokens` are real (LeRobot pads the prompt to that length; padded tokens
    are computed and masked out)."""
    torch.manual_seed(0)
    batch = {camera: torch.rand(1, 3, 224, 224) for camera in CAMERAS}
    batch["observation.state"] = torch.rand(1, STATE) * 2 - 1
    batch["observation.language.tokens"] = torch.randint(4, 260, (1, prompt))
    batch["observation.language.attention_mask"] = torch.arange(prompt)[None] < real_tokens
    batch["action"] = torch.randn(1, chunk, ACTION)
    batch["action_is_pad"] = torch.zeros(1, chunk, dtype=torch.bool)
    if future:
        for camera in CAMERAS:
            batch[f"swol_future.{camera}"] = torch.rand(1, 3, 224, 224)
        batch["swol_future.observation.state"] = torch.rand(1, STATE) * 2 - 1
    return batch


def tie_layers(layers: torch.nn.ModuleList) -> None:
    """Make every layer of `layers` use layer 0's weights; each layer keeps its own modules (and so its own
    `layer_idx` for key/value caches)."""
    first = layers[0]
    for index in range(1, len(layers)):
        layer = layers[index]
        for module, source in zip(layer.modules(), first.modules(), strict=True):
            for key in list(module._parameters):  # noqa: SLF001
                module._parameters[key] = source._parameters[key]  # noqa: SLF001


def repeat_first_layer(layers: torch.nn.ModuleList, depth: int) -> None:
    """Grow a 1-layer Llama stack to `depth` layers that use layer 0's modules (so its weights), each with its
    own attention module for its `layer_idx`: the untied model never has to exist in memory."""
    first = layers[0]
    for index in range(1, depth):
        layer = copy.copy(first)
        layer._modules = dict(first._modules)  # noqa: SLF001
        layer._modules["self_attn"] = attention = copy.copy(first.self_attn)  # noqa: SLF001
        attention.layer_idx = index
        layers.append(layer)


def untied_parameters(module: torch.nn.Module) -> int:
    """The parameter count of the untied model: a shared layer counts once per use."""
    return sum(parameter.numel() for _, parameter in module.named_parameters(remove_duplicate=False))


def drop_gradients(module: torch.nn.Module) -> None:
    """Free each parameter's gradient as soon as backward has accumulated it (the compute stays)."""

    def drop(parameter):
        parameter.grad = None

    for parameter in module.parameters():
        if parameter.requires_grad:
            parameter.register_post_accumulate_grad_hook(drop)


def pi_setup(config, details: str) -> str:
    return (
        f"{config.paligemma_variant} + {config.action_expert_variant}, SigLIP so400m, 224 px, 2 cameras, "
        f"{config.tokenizer_max_length} prompt tokens, chunk {config.chunk_size}, batch 1, {details}"
    )


def seconds(function, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        function()
    return (time.perf_counter() - start) / calls


# --- parts ---------------------------------------------------------------------------------------------------
def part_gf(args) -> dict:
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.policies.factory import make_policy_config
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Pytorch

    from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER

    torch.manual_seed(0)
    config = make_policy_config("gf_vla", device="cpu", dtype=torch.float32, text_tokenizer_name=BYTE_TOKENIZER,
                                chunk_size=10, n_action_steps=10, **pi_features())  # fmt: skip
    policy = GFVLAPolicy(config).eval()
    policy.model.train_steps.fill_(config.refinement_warmup_steps)
    torch.nn.init.normal_(policy.model.gateflow.enhance[-1].weight, std=0.02)  # E != 0: the enhancement is real
    model, batch = policy.model, pi_batch(config.chunk_size, config.tokenizer_max_length)
    pi05_sampler = types.MethodType(VLAExtPI05Pytorch.sample_actions, model)
    cases = {
        "PI05": (True, {}),
        "GF-VLA, N = 2, KV reuse": (False, {"refinement_kv_reuse": True, "refinement_start_time": 1.0}),
        "GF-VLA, N = 2, full prefix": (False, {"refinement_kv_reuse": False, "refinement_start_time": 1.0}),
        "GF-VLA, N = 2, KV reuse, from t = 0.5": (False, {"refinement_kv_reuse": True, "refinement_start_time": 0.5}),
        "GF-VLA, N = 2, KV reuse, from t = 0.2": (False, {"refinement_kv_reuse": True, "refinement_start_time": 0.2}),
    }  # fmt: skip

    def measure(case) -> float:
        is_base, options = case
        for name, value in options.items():
            setattr(config, name, value)
        if is_base:
            model.sample_actions = pi05_sampler
        else:
            model.__dict__.pop("sample_actions", None)
        with torch.no_grad():
            return seconds(lambda: policy.predict_action_chunk(batch), args.calls)

    return dict(
        rounds=interleaved(cases, measure, args.rounds),
        parameters=untied_parameters(policy),
        setup=pi_setup(config, f"{config.num_inference_steps} Euler steps, N = {config.refinement_iterations}"),
    )


def part_gf_train(args) -> dict:
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.policies.factory import make_policy_config
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy

    from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER

    torch.manual_seed(0)
    config = make_policy_config("gf_vla", device="cpu", dtype=torch.float32, text_tokenizer_name=BYTE_TOKENIZER,
                                chunk_size=10, n_action_steps=10, gradient_checkpointing=True,
                                **pi_features())  # fmt: skip
    policy = GFVLAPolicy(config).train()
    policy.model.train_steps.fill_(config.refinement_warmup_steps)  # gamma fully warmed up
    torch.nn.init.normal_(policy.model.gateflow.enhance[-1].weight, std=0.02)
    tie_layers(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    drop_gradients(policy)
    batch = pi_batch(config.chunk_size, config.tokenizer_max_length)
    cases = {"PI05": lambda b: VLAExtPI05Policy.forward(policy, b), "GF-VLA": policy.forward}
    return dict(
        rounds=training_rounds(cases, batch, args),
        parameters=untied_parameters(policy),
        setup=pi_setup(config, "gradient checkpointing, forward + backward (A* gate, full gamma, no EMA)"),
    )


def training_rounds(forwards: dict, batch: dict, args, others: dict | None = None) -> dict[str, list[float]]:
    """Every round's seconds of forward + backward per case, with `others` (name: a call to time as it is)
    interleaved in the same rounds."""

    def step(forward):
        def run():
            loss, _ = forward(batch)
            loss.backward()

        return run

    cases = {name: step(forward) for name, forward in forwards.items()} | (others or {})
    return interleaved(cases, lambda run: seconds(run, args.calls), args.rounds)


def part_swol(args) -> dict:
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.policies.factory import get_policy_class, make_policy_config
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi0 import VLAExtPI0Policy

    from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER

    torch.manual_seed(0)
    config = make_policy_config("swol_pi0", device="cpu", dtype=torch.float32, text_tokenizer_name=BYTE_TOKENIZER,
                                chunk_size=10, n_action_steps=10, gradient_checkpointing=True,
                                **pi_features())  # fmt: skip
    policy = get_policy_class("swol_pi0")(config).train()
    tie_layers(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    drop_gradients(policy)
    batch = pi_batch(config.chunk_size, config.tokenizer_max_length, future=True)

    from lerobot_policy_vla_ext.swol.swol_common import split_future

    cases = {"pi0": lambda b: VLAExtPI0Policy.forward(policy, b), "SWOL-pi0": policy.forward}
    future = split_future(batch)
    target_layer = config.swol_layers[1]
    auxiliary = lambda: policy._auxiliary_pass(batch, future, target_layer)  # noqa: E731, SLF001  (no grad)
    rounds = training_rounds(cases, batch, args, others={"auxiliary pass alone": auxiliary})
    return dict(rounds=rounds, parameters=untied_parameters(policy),
                setup=pi_setup(config, f"target layer {target_layer} of 18, {config.swol_predictor} predictor, "
                                       "gradient checkpointing, forward + backward"))  # fmt: skip


LLAMA_2_7B = dict(model_type="llama", hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                  num_attention_heads=32, num_key_value_heads=32, vocab_size=32000, max_position_embeddings=4096,
                  rms_norm_eps=1e-5)  # fmt: skip
DINOV2_L_REG = dict(model_type="dinov2_with_registers", hidden_size=1024, num_hidden_layers=24, num_attention_heads=16,
                    intermediate_size=4096, patch_size=14, image_size=518, num_register_tokens=4)  # fmt: skip
SIGLIP_SO400M = dict(
    model_type="siglip_vision_model",
    hidden_size=1152,
    intermediate_size=4304,
    num_hidden_layers=27,
    num_attention_heads=16,
    patch_size=14,
    image_size=224,
)  # the vision tower MVP keeps


def mvp_policy():
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_policy_config
    from lerobot_policy_vla_ext.mvp.modeling_mvp import MVPPolicy

    from lerobot_vla_ext.backbones.tokenizers import BYTE_TOKENIZER

    names = ("facebook/dinov2-with-registers-large", "google/siglip-so400m-patch14-224")
    lm = "meta-llama/Llama-2-7b-hf"
    small_lm = {**LLAMA_2_7B, "num_hidden_layers": 1}  # built with one layer, then grown to 32 tied layers
    configs = {names[0]: DINOV2_L_REG, names[1]: SIGLIP_SO400M, lm: small_lm}
    features = dict(input_features={"observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 224, 224))},
                    output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))})  # fmt: skip
    config = make_policy_config("mvp", device="cpu", vision_backbones=names, language_model=lm,
                                tokenizer_name=BYTE_TOKENIZER, backbone_configs=configs, pool_size=(2, 2),
                                n_action_steps=1, **features)  # fmt: skip
    torch.manual_seed(0)
    policy = MVPPolicy(config).eval()
    language_model = policy.model.language_model
    repeat_first_layer(language_model.layers, LLAMA_2_7B["num_hidden_layers"])
    language_model.config.num_hidden_layers = LLAMA_2_7B["num_hidden_layers"]
    return policy


def part_mvp(args) -> dict:
    lengths = (0, 8, 128)
    policy = mvp_policy()  # one model; K only sizes the memory, which `reset` rebuilds from the config
    observation = {
        "observation.images.image": torch.rand(1, 3, 224, 224),
        "observation.language.tokens": torch.randint(4, 260, (1, 32)),
        "observation.language.attention_mask": torch.arange(32)[None] < 20,
    }

    def measure(k) -> float:
        policy.config.history_length = k
        policy.reset()
        with torch.no_grad():
            _, pooled = policy._current(observation)  # noqa: SLF001
            for _ in range(k):  # a full memory of K steps (what K executed steps leave), not timed
                policy.memory.push(pooled, torch.zeros(1, ACTION))
            return seconds(lambda: policy.select_action(observation), args.calls)

    rounds = interleaved({f"K = {k}": k for k in lengths}, measure, args.rounds)
    return dict(rounds=rounds, parameters=untied_parameters(policy),
                setup="DINOv2-L/14 reg + SigLIP so400m/14 at 224 px, Llama-2-7B shape (32 tied layers), DiT-B, "
                      "1 camera, pool 2 x 2, chunk 16, DDIM 10 + CFG, re-planning every step, batch 1")  # fmt: skip


PARTS = {"gf": part_gf, "gf_train": part_gf_train, "swol": part_swol, "mvp": part_mvp}


def report(results: Path, output: Path | None) -> None:
    lines = ["# Overheads at the papers' sizes", ""]
    rows = {
        "gf": [("GF-VLA action chunk, N = 2, KV reuse / PI05", "GF-VLA, N = 2, KV reuse", "PI05"),
               ("GF-VLA action chunk, N = 2, full prefix / PI05", "GF-VLA, N = 2, full prefix", "PI05"),
               ("GF-VLA action chunk, N = 2, KV reuse, from t = 0.5 / PI05", "GF-VLA, N = 2, KV reuse, from t = 0.5",
                "PI05"),
               ("GF-VLA action chunk, N = 2, KV reuse, from t = 0.2 / PI05", "GF-VLA, N = 2, KV reuse, from t = 0.2",
                "PI05")],
        "gf_train": [("GF-VLA training step (forward + backward) / PI05", "GF-VLA", "PI05")],
        "swol": [("SWOL-pi0 training step (forward + backward) / pi0", "SWOL-pi0", "pi0"),
                 ("SWOL's auxiliary pass alone / pi0 training step", "auxiliary pass alone", "pi0")],
        "mvp": [("MVP select_action K = 8 / K = 0", "K = 8", "K = 0"),
                ("MVP select_action K = 128 / K = 0", "K = 128", "K = 0")],
    }  # fmt: skip
    for part, part_rows in rows.items():
        path = results / f"{part}.json"
        if not path.exists():
            lines += [f"## `{part}`: not measured yet", ""]
            continue
        data = json.loads(path.read_text())
        if "rounds" not in data:
            lines += [f"## `{part}`: measured before every round was kept; measure again with --force", ""]
            continue
        rounds = data["rounds"]
        lines += [
            f"## `{part}`: {data['setup']}",
            "",
            f"{data['machine']}; {data['parameters'] / 1e9:.2f} B parameters; peak RSS {data['peak_gb']:.1f} GB; "
            f"part wall time {data['wall_min']:.1f} min. Command: `{data['command']}`."
            + (f" Parameter count {data['parameters_note']}." if "parameters_note" in data else ""),
            "",
            "| case | median | every round, in the order they ran |",
            "|---|---:|---|",
            *(
                f"| {name} | {statistics.median(values):.2f} s | {', '.join(f'{v:.2f}' for v in values)} s |"
                for name, values in rounds.items()
            ),  # fmt: skip
            "",
            "| ratio | measured (range of the rounds' ratios) |",
            "|---|---:|",
            *(f"| {label} | {ratio_cell(rounds[top], rounds[bottom])} |" for label, top, bottom in part_rows),
            "",
        ]
    publish(lines, output)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=list(PARTS))
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--calls", type=int, default=1)
    parser.add_argument("--threads", type=int, default=max(1, os.cpu_count() or 1))
    parser.add_argument("--results-dir", type=Path, default=RESULTS)
    parser.add_argument("--force", action="store_true")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    if args.report:
        report(args.results_dir, args.output)
        return
    if args.part is None:
        parser.error("give --part NAME or --report")
    path = args.results_dir / f"{args.part}.json"
    if path.exists() and not args.force:
        print(f"{path} exists (measured earlier); --force measures again")
        return
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    data = PARTS[args.part](args)
    data.update(
        medians=medians(data["rounds"]),
        machine=machine_line(args.rounds) + f" {args.threads} torch thread(s)",
        peak_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        wall_min=(time.perf_counter() - start) / 60,
        command=" ".join(["python", "benchmarks/paper_size.py", *sys.argv[1:]]),
    )
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")
    print(json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
