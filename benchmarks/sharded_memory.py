"""What fits where: bytes per GPU of the sharded training state of each type at its paper size.

Each type's paper preset is built on the meta device (no memory, no weights: the real module tree and parameter
shapes); its trainable parameters are counted, and the per-GPU bytes of weights + gradients + AdamW's two moments
are computed at FSDP degree 1, 2 and 8:

- fp32: 4 + 4 + 8 = 16 bytes per trainable parameter (and 4 per frozen one), divided by the degree;
- bf16 (`--policy.dtype=bfloat16`, LeRobot's pi0 / pi0.5 keep the vision tower and norms in fp32): each
  parameter's own dtype for weight, gradient and both moments (2 + 2 + 4 bytes for a bf16 one).

Activations, the all-gathered unit in flight (one layer pair: about 0.13 GB in fp32 at pi0.5's size) and
`--accelerator.mixed_precision=bf16` (which keeps fp32 master weights: the fp32 column) come on top.

    python benchmarks/sharded_memory.py --output benchmarks/results/sharded_memory.md

Types whose paper presets name hub backbones (OFT: OpenVLA-7B; MVP: Llama-2-7B, DINOv2, SigLIP) need the hub's
config files to be built; offline they are listed as not computed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from pathlib import Path
from unittest import mock

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ["vla_ext_pi05_tiny_cpu", "gf_vla_libero", "swol_pi0_paper", "swol_pi0fast_paper", "vla_ext_oft_paper",
           "swol_oft_paper", "mvp_finetune_paper"]  # fmt: skip
DEGREES = (1, 2, 8)


def build_on_meta(preset: str, work: Path) -> nn.Module:
    """The preset's policy with the sizes it trains at (for `vla_ext_pi05_tiny_cpu`: LeRobot's pi0.5 sizes, the
    GF-VLA base), on the meta device."""
    import draccus
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.factory import get_policy_class

    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import pi_features

    cfg = draccus.parse(config_class=TrainPipelineConfig, config_path=str(ROOT / "configs" / f"{preset}.json"),
                        args=["--dataset.repo_id=local/x"])  # fmt: skip
    config = cfg.policy
    if preset == "vla_ext_pi05_tiny_cpu":  # pi0.5 at LeRobot's size, the base of GF-VLA's paper preset
        from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER

        config = dataclasses.replace(config, paligemma_size=None, action_expert_size=None,
                                     vision_variant="siglip_so400m", image_resolution=(224, 224),
                                     text_tokenizer_name=PALIGEMMA_TOKENIZER)  # fmt: skip
    if config.type in ("vla_ext_pi0fast", "swol_pi0fast"):
        from test_fast_tokenizer import smooth_chunks

        from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer

        fitted = FASTActionTokenizer.fit(smooth_chunks(50, config.chunk_size), normalization="QUANTILES")
        config.action_tokenizer_name = str(fitted.save_pretrained(work / "fast"))
        config.text_tokenizer_name = "lerobot_vla_ext/byte-tokenizer-fast"  # PaliGemma's 257k rows are counted below
    features = pi_features()
    if config.type == "mvp" and config.action_layout != "xyz_gripper":
        from lerobot.configs import FeatureType, PolicyFeature

        features["output_features"] = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    config.input_features, config.output_features = features["input_features"], features["output_features"]
    with torch.device("meta"), mock.patch.object(nn.Module, "to", lambda self, *a, **k: self):
        return get_policy_class(config.type)(config)


def count(policy: nn.Module) -> dict:
    params = list(policy.parameters())
    return {"params": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad)}  # fmt: skip


def gib(n: float) -> str:
    return f"{n / 2**30:.1f}"


def row(preset: str, policy_type: str, counts: dict, note: str = "") -> str:
    total, trainable = counts["params"], counts["trainable"]
    frozen = total - trainable
    fp32 = 16 * trainable + 4 * frozen
    bf16 = 8 * trainable + 2 * frozen  # all-bf16 bound (LeRobot keeps a few modules in fp32: between the two)
    cells = [gib(fp32 / d) for d in DEGREES] + [gib(bf16 / d) for d in DEGREES]
    return f"| `{policy_type}` ({preset}) | {total / 1e9:.2f} B | {trainable / 1e9:.2f} B | " + " | ".join(cells) + \
        f" | {note} |"  # fmt: skip


def main() -> None:
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    header = ("| type (preset) | parameters | trainable | fp32, FSDP 1 | fp32, 2 | fp32, 8 | bf16, FSDP 1 | bf16, 2 | "
              "bf16, 8 | |\n|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for preset in PRESETS:
            try:
                policy = build_on_meta(preset, Path(work))
            except Exception as error:  # noqa: BLE001  (a hub backbone offline: say so in the table)
                reason = f"{type(error).__name__}: {str(error).splitlines()[0][:140]}"
                rows.append(f"| ({preset}) | not computed: {reason} |")
                continue
            counts = count(policy)
            note = "PaliGemma vocabulary: byte tokenizer (the 257k-row embedding is not built)" if "pi0fast" in preset \
                else ""  # fmt: skip
            label = "its preset at LeRobot's pi0.5 size" if preset == "vla_ext_pi05_tiny_cpu" else preset
            rows.append(row(label, policy.config.type, counts, note))
            del policy
    text = ("GiB per GPU of weights + gradients + AdamW moments, sharded over the FSDP degree (no activations); "
            "computed by `python benchmarks/sharded_memory.py` from each preset's model built on the meta device.\n\n"
            + header + "\n" + "\n".join(rows) + "\n")  # fmt: skip
    if args.output:
        args.output.write_text(text)
    print(text)


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
