"""OpenVLA checkpoints (`openvla/openvla-7b`, and folders laid out as it is) read without their remote code.

OpenVLA-OFT fine-tunes OpenVLA-7B, so `vla_ext_oft --policy.openvla_path=openvla/openvla-7b` starts there: its
two vision towers, its projector and its Llama-2 LM, strictly by parameter name. What is read:

- `config.json` (`model_type` "openvla", Prismatic's OpenVLAConfig): `timm_model_ids` (the fused towers, DINOv2
  ViT-L/14 with registers, then SigLIP so400m/14), `image_sizes`, `timm_override_act_layers`, `text_config`
  (the LM; transformers' LlamaConfig defaults fill what it leaves out, as in OpenVLA's own config class);
- the safetensors files (one, or the shards of `model.safetensors.index.json`): `vision_backbone.featurizer.*`
  and `vision_backbone.fused_featurizer.*` (timm ViTs, LayerScale `gamma` renamed `scale_factor` by OpenVLA),
  `projector.fc1 / fc2 / fc3`, `language_model.model.*`, `language_model.lm_head.weight`.

Its Python files (configuration_prismatic.py, modeling_prismatic.py: remote code) are neither downloaded nor run.
The towers become transformers' Dinov2WithRegistersModel and SiglipVisionModel: the sizes come from the weights'
shapes, the head count from the tower's family (64 channels per head in DINOv2 ViT-L/14, 72 in SigLIP
so400m/14), the activation from timm's definition (exact GELU for both; OpenVLA overrides none). The mapping:
timm's fused `qkv` split into q / k / v, DINOv2's class token given a zero position embedding (timm adds
position embeddings to the patches only), SigLIP's `pos_embed` as its position embedding table. Not read, and
why: `language_model.lm_head.weight` (OFT regresses actions from hidden states) and SigLIP's attention-pooling
head `attn_pool.*` (OFT reads patch features). Not in OpenVLA, so initialized: DINOv2's mask token (used only
for masked pretraining), SigLIP's pooling head, and OFT's proprio projector and action head.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from lerobot_vla_ext.checks import ConfigError, hub_errors, hub_failure, local_or_repo_id

logger = logging.getLogger(__name__)

OPENVLA_MODEL_TYPE = "openvla"
# timm id -> (transformers model type, channels per attention head)
TOWERS = {
    "vit_large_patch14_reg4_dinov2.lvd142m": ("dinov2_with_registers", 64),
    "vit_so400m_patch14_siglip_224": ("siglip_vision_model", 72),
}
OPENVLA_VISION_BACKBONES = ("facebook/dinov2-with-registers-large", "google/siglip-so400m-patch14-224")
ACTIVATIONS = {None: "gelu", "gelu": "gelu", "gelu_tanh": "gelu_pytorch_tanh", "quick_gelu": "quick_gelu"}
SOURCES = ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer.")
NOT_READ = ("language_model.lm_head.", "vision_backbone.fused_featurizer.attn_pool.")
NEW_IN_OFT = ("proprio.", "action_head.", "visual.encoders.0.model.embeddings.mask_token",
              "visual.encoders.1.model.head.")  # fmt: skip


@dataclass
class OpenVLACheckpoint:
    """A read OpenVLA folder: its config.json and its safetensors files."""

    name: str
    folder: Path
    config: dict
    weight_files: list[Path]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        from safetensors import safe_open

        shapes = {}
        for file in self.weight_files:
            with safe_open(str(file), "pt") as weights:
                shapes |= {key: tuple(weights.get_slice(key).get_shape()) for key in weights.keys()}  # noqa: SIM118
        return shapes


def read_openvla(name_or_path: str, flag: str = "--policy.openvla_path") -> OpenVLACheckpoint:
    """The folder (or hub repo: only its JSON and safetensors files are fetched) of an OpenVLA checkpoint."""
    folder = local_or_repo_id(name_or_path, flag)
    if isinstance(folder, str):
        from huggingface_hub import snapshot_download

        try:
            folder = Path(snapshot_download(folder, allow_patterns=["*.json", "*.safetensors"]))
        except hub_errors() as error:
            raise hub_failure(flag, str(name_or_path), error) from None
    config_file = folder / "config.json"
    config = json.loads(config_file.read_text()) if config_file.is_file() else {}
    if config.get("model_type") != OPENVLA_MODEL_TYPE:
        raise ConfigError(f"`{flag}` {name_or_path}: config.json model_type {config.get('model_type')!r}, not "
                          f"{OPENVLA_MODEL_TYPE!r} (an openvla/openvla-7b-shaped folder).")  # fmt: skip
    towers = list(config.get("timm_model_ids") or [])
    if not config.get("use_fused_vision_backbone", True) or towers != list(TOWERS):
        raise ConfigError(f"`{flag}` {name_or_path}: vision towers {towers}; readable here: {list(TOWERS)} (fused, "
                          "OpenVLA-7B's dinosiglip-vit-so-224px).")  # fmt: skip
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        files = sorted({folder / name for name in json.loads(index.read_text())["weight_map"].values()})
    else:
        files = sorted(folder.glob("*.safetensors"))
    if not files or not all(file.is_file() for file in files):
        raise ConfigError(f"`{flag}` {name_or_path}: no safetensors weights (or a shard of its index is missing).")
    return OpenVLACheckpoint(str(name_or_path), folder, config, files)


def _blocks(shapes: dict, prefix: str) -> int:
    return len({key.split(".")[3] for key in shapes if key.startswith(prefix + "blocks.")})


def backbone_configs(checkpoint: OpenVLACheckpoint) -> tuple[dict, dict, dict]:
    """transformers config dicts (as `mvp_encoders.config_to_dict` writes them) of the DINOv2 tower, the SigLIP
    tower and the LM, from the checkpoint's config and weight shapes (module docstring)."""
    from transformers import AutoConfig

    from lerobot_vla_ext.backbones.mvp_encoders import config_to_dict

    shapes, config = checkpoint.shapes(), checkpoint.config
    sizes = list(config.get("image_sizes") or [224, 224])
    overrides = list(config.get("timm_override_act_layers") or [None, None])
    towers = []
    for index, (prefix, (model_type, head_width)) in enumerate(zip(SOURCES, TOWERS.values(), strict=True)):
        width, _, patch, _ = shapes[prefix + "patch_embed.proj.weight"]
        hidden = shapes[prefix + "blocks.0.mlp.fc1.weight"][0]
        ratio_fits = model_type != "dinov2_with_registers" or hidden % width == 0  # transformers' int mlp_ratio
        if width % head_width or overrides[index] not in ACTIVATIONS or not ratio_fits:
            raise ConfigError(f"`--policy.openvla_path` {checkpoint.name}: tower {index} (width {width}, activation "
                              f"{overrides[index]!r}) is not a {list(TOWERS)[index]}.")  # fmt: skip
        common = dict(hidden_size=width, num_hidden_layers=_blocks(shapes, prefix),
                      num_attention_heads=width // head_width, patch_size=patch, image_size=sizes[index],
                      layer_norm_eps=1e-6, hidden_act=ACTIVATIONS[overrides[index]])  # fmt: skip
        if model_type == "dinov2_with_registers":
            extra = dict(mlp_ratio=hidden // width, num_register_tokens=shapes[prefix + "reg_token"][1], qkv_bias=True)
        else:
            extra = dict(intermediate_size=hidden)
        towers.append(config_to_dict(AutoConfig.for_model(model_type, **common, **extra)))
    # The LM is built in torch's default dtype, as the separate backbones are (OpenVLA stores bfloat16).
    text = {key: value for key, value in (config.get("text_config") or {}).items()
            if key not in ("model_type", "torch_dtype", "dtype")}  # fmt: skip
    language = config_to_dict(
        AutoConfig.for_model((config.get("text_config") or {}).get("model_type", "llama"), **text)
    )
    return towers[0], towers[1], language


def _tower_names(kind: str, key: str) -> list[tuple[str, slice | None]]:
    """(our name, the rows of the source tensor it takes) for one timm tower tensor `key` (without prefix)."""
    if key.startswith("blocks."):
        _, block, rest = key.split(".", 2)
        layer = f"encoder.layer.{block}." if kind == "dinov2_with_registers" else f"encoder.layers.{block}."
        attention = "attention." if kind == "dinov2_with_registers" else "self_attn."
        part, leaf = rest.rsplit(".", 1)
        if part == "attn.qkv":
            return [(f"{layer}{attention}{name}_proj.{leaf}", index) for index, name in enumerate("qkv")]
        renamed = {
            "attn.proj": f"{attention}{'o_proj' if kind == 'dinov2_with_registers' else 'out_proj'}",
            "ls1": "layer_scale1", "ls2": "layer_scale2",
            "norm1": "norm1" if kind == "dinov2_with_registers" else "layer_norm1",
            "norm2": "norm2" if kind == "dinov2_with_registers" else "layer_norm2",
            "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
        }  # fmt: skip
        leaf = "lambda1" if leaf in ("scale_factor", "gamma") else leaf
        return [(f"{layer}{renamed[part]}.{leaf}", None)]
    if kind == "dinov2_with_registers":
        top = {"cls_token": "embeddings.cls_token", "reg_token": "embeddings.register_tokens",
               "pos_embed": "embeddings.position_embeddings", "patch_embed.proj.weight":
               "embeddings.patch_embeddings.projection.weight", "patch_embed.proj.bias":
               "embeddings.patch_embeddings.projection.bias", "norm.weight": "layernorm.weight",
               "norm.bias": "layernorm.bias"}  # fmt: skip
    else:
        top = {"pos_embed": "embeddings.position_embedding.weight", "patch_embed.proj.weight":
               "embeddings.patch_embedding.weight", "patch_embed.proj.bias": "embeddings.patch_embedding.bias",
               "norm.weight": "post_layernorm.weight", "norm.bias": "post_layernorm.bias"}  # fmt: skip
    return [(top[key], None)] if key in top else []


def our_names(key: str) -> list[tuple[str, int | None]]:
    """Where an OpenVLA tensor goes in OFTModel (`model.` of the policy not included): [(name, qkv part)]."""
    for index, (prefix, kind) in enumerate(zip(SOURCES, (v[0] for v in TOWERS.values()), strict=True)):
        if key.startswith(prefix):
            return [
                (f"visual.encoders.{index}.model.{name}", part) for name, part in _tower_names(kind, key[len(prefix) :])
            ]
    if key.startswith("projector.fc"):
        layer = {"fc1": 0, "fc2": 2, "fc3": 4}[key.split(".")[1]]
        return [(f"visual.mlp.{layer}.{key.rsplit('.', 1)[1]}", None)]
    if key.startswith("language_model.model."):
        return [("language_model." + key[len("language_model.model.") :], None)]
    return []


def _converted(key: str, tensor: torch.Tensor, part: int | None) -> torch.Tensor:
    if part is not None:  # timm's fused qkv: rows [q; k; v]
        return tensor.chunk(3, dim=0)[part]
    if key == "vision_backbone.featurizer.pos_embed":  # a zero position embedding for the class token
        return torch.cat([tensor.new_zeros(1, 1, tensor.shape[-1]), tensor], dim=1)
    if key == "vision_backbone.fused_featurizer.pos_embed":
        return tensor[0]
    return tensor


@torch.no_grad()
def load_openvla_weights(model: nn.Module, checkpoint: OpenVLACheckpoint) -> int:
    """Copy every OpenVLA tensor into `model` (an OFTModel before LoRA) by name; refuse anything unaccounted
    for (module docstring) in one line. Returns the number of tensors written."""
    from safetensors import safe_open

    targets = model.state_dict(keep_vars=True)
    written, unplaced, mismatched = set(), [], []
    for file in checkpoint.weight_files:
        with safe_open(str(file), "pt") as weights:
            for key in weights.keys():  # noqa: SIM118
                names = our_names(key)
                if not names:
                    if not key.startswith(NOT_READ):
                        unplaced.append(key)
                    continue
                tensor = weights.get_tensor(key)
                for name, part in names:
                    value = _converted(key, tensor, part)
                    if name not in targets:
                        unplaced.append(key)
                    elif tuple(targets[name].shape) != tuple(value.shape):
                        mismatched.append(f"{key} {tuple(value.shape)} -> {name} {tuple(targets[name].shape)}")
                    else:
                        targets[name].copy_(value)
                        written.add(name)
    missing = sorted(name for name in targets if name not in written and not name.startswith(NEW_IN_OFT)
                     and not name.endswith("rotary_emb.inv_freq"))  # fmt: skip
    if unplaced or mismatched or missing:
        details = "; ".join(f"{label}: {items[:3]}{' ...' if len(items) > 3 else ''}"
                            for label, items in (("not placed", unplaced), ("shape mismatch", mismatched),
                                                 ("not in the checkpoint", missing)) if items)  # fmt: skip
        raise ConfigError(
            f"`--policy.openvla_path` {checkpoint.name} does not load into vla_ext_oft by name: {details}."
        )
    logger.info("OpenVLA weights from %s: %d tensors (lm_head and SigLIP's pooling head not read); new: the "
                "proprio projector and the action head.", checkpoint.name, len(written))  # fmt: skip
    return len(written)
