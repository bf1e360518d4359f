"""MVP's backbones: vision encoders giving patch-token grids, and the causal LM, by hub name or local preset.

A name containing "/" is a hub model (or a local folder laid out as one; `from_pretrained`, never with remote
code); any other name is one of the presets below ("dinov2_tiny", "siglip_vision_tiny": a SiglipVisionModel,
not the pi family's "siglip_tiny" tower size; "cnn", "cnn_tiny"), built from a transformers config without
weights (tests, CPU runs, offline).

- A dual model (SigLIP's `SiglipModel`, text and vision, as `google/siglip-so400m-patch14-224` is on the hub)
  gives its vision tower: the model is built from the config's `vision_config` (SiglipVisionModel; transformers
  maps the checkpoint's `vision_model.*` weights onto it; the text tower is not loaded).
- Tokens before the patches (DINOv2's CLS, DINOv2-with-registers' CLS and registers; SigLIP has none) are
  dropped by count: the sequence length minus the (image size / config's `patch_size`)^2 patches.
- `image_size` (CogACT: 224 px for both, a 16 x 16 grid at patch 14) resizes the input; DINOv2 interpolates
  its position embeddings itself (its hub config says 518 px), SigLIP is told to when the size differs.
- `saved_config` (a transformers config dict, as `config_to_dict` writes it) builds the model without weights
  and without the hub: loading an MVP checkpoint, whose file holds every backbone weight.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn
from torch.nn import functional as F  # noqa: N812
from transformers import AutoConfig, AutoModel

from lerobot_vla_ext.checks import reading_from_hub

VISION_PRESETS: dict[str, dict] = {
    "dinov2_tiny": dict(model_type="dinov2", hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                        intermediate_size=64, patch_size=8, image_size=32),
    "siglip_vision_tiny": dict(model_type="siglip_vision_model", hidden_size=32, num_hidden_layers=1,
                        num_attention_heads=2, intermediate_size=64, patch_size=8, image_size=32),
    "cnn": dict(model_type="cnn", channels=(16, 32, 64), image_size=64),
    "cnn_tiny": dict(model_type="cnn", channels=(8, 16), image_size=32),
}  # fmt: skip
LM_PRESETS: dict[str, dict] = {
    "llama_tiny": dict(model_type="llama", hidden_size=32, num_hidden_layers=1, num_attention_heads=4,
                       num_key_value_heads=4, intermediate_size=64, vocab_size=260, max_position_embeddings=2048),
    "llama_mini": dict(model_type="llama", hidden_size=64, num_hidden_layers=2, num_attention_heads=4,
                       num_key_value_heads=4, intermediate_size=128, vocab_size=260, max_position_embeddings=4096),
    "llama_small": dict(model_type="llama", hidden_size=128, num_hidden_layers=4, num_attention_heads=4,
                        num_key_value_heads=4, intermediate_size=256, vocab_size=260, max_position_embeddings=4096),
}  # fmt: skip
# Pixel normalization each family was trained with (images arrive in [0, 1]); their hub image processors'.
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
PIXEL_STATS = {
    "dinov2": IMAGENET,
    "dinov2_with_registers": IMAGENET,
    "siglip_vision_model": ((0.5,) * 3, (0.5,) * 3),
}


def check_backbone_names(vision_backbones, language_model: str) -> None:
    """The config-level check of `--policy.vision_backbones` / `--policy.language_model` (mvp, vla_ext_oft)."""
    from lerobot_vla_ext.checks import ConfigError

    if len(vision_backbones) > 1 and all(len(name) == 1 for name in vision_backbones):
        text = "".join(vision_backbones)
        if text.startswith("["):  # with --config_path, LeRobot parses flag values as JSON
            names = ",".join(f'"{name.strip()}"' for name in text.strip("[]").split(","))
            hint = f"with --config_path, flag values are JSON: --policy.vision_backbones='[{names}]'"
        else:
            hint = f"give a list, e.g. --policy.vision_backbones='[{text}]'"
        raise ConfigError(f"`--policy.vision_backbones` got the letters of {text!r}, not names: {hint}.")
    for flag, names, presets in [("--policy.vision_backbones", vision_backbones, VISION_PRESETS),
                                 ("--policy.language_model", [language_model], LM_PRESETS)]:  # fmt: skip
        for name in names:
            if "/" not in name and name not in presets:
                raise ConfigError(f"`{flag}` {name!r} is neither a hub name (owner/model) nor a preset "
                                  f"{sorted(presets)}.")  # fmt: skip


def _check_name(kind: str, name: str, presets: dict) -> None:
    if "/" not in name and name not in presets:
        raise ValueError(f"`{kind}` {name!r} is neither a hub name (owner/model) nor a preset {sorted(presets)}.")


class SmallCNN(nn.Module):
    """Strided 3x3 conv blocks (each halves the resolution): (B, 3, H, W) -> (B, C, H / 2^n, W / 2^n)."""

    def __init__(self, channels: tuple[int, ...]):
        super().__init__()
        layers, previous = [], 3
        for width in channels:
            layers += [nn.Conv2d(previous, width, 3, stride=2, padding=1), nn.GroupNorm(1, width), nn.GELU()]
            previous = width
        self.net = nn.Sequential(*layers)
        self.out_dim = previous

    def forward(self, images: Tensor) -> Tensor:
        return self.net(images)


FEATURE_LAYER_LAST = -1  # the model's `last_hidden_state` (after its final norm)


class VisionEncoder(nn.Module):
    """One backbone: images (B, 3, H, W) in [0, 1] -> patch-token grid (B, h, w, C).

    `feature_layer`: -1 = the model's last_hidden_state; k >= 0 or another negative k = transformers'
    `hidden_states[k]` (0 = the embeddings; -2 = the input of the last block, i.e. the penultimate block's
    output, which CogACT / Prismatic read). Ignored by the CNN."""

    def __init__(self, name: str, feature_layer: int = FEATURE_LAYER_LAST, image_size: int | None = None,
                 saved_config: dict | None = None):  # fmt: skip
        super().__init__()
        self.feature_layer = feature_layer
        _check_name("vision_backbones", name, VISION_PRESETS)
        preset = VISION_PRESETS.get(name)
        self.kind = preset["model_type"] if preset else None
        self.interpolate = False
        if self.kind == "cnn":
            self.model = SmallCNN(tuple(preset["channels"]))
            self.image_size, self.out_dim, self.patch_size = image_size or preset["image_size"], self.model.out_dim, 0
            mean, std = (0.0,) * 3, (1.0,) * 3
        else:
            if preset:
                options = {k: v for k, v in preset.items() if k != "model_type"}
                self.model = AutoModel.from_config(AutoConfig.for_model(preset["model_type"], **options))
            elif saved_config is not None:
                self.model = AutoModel.from_config(config_from_dict(saved_config))
            else:
                with reading_from_hub(name, "--policy.vision_backbones"):
                    config = AutoConfig.from_pretrained(name)
                    config = getattr(config, "vision_config", None) or config  # a dual model's vision tower
                    self.model = AutoModel.from_pretrained(name, config=config)
            config = self.model.config
            self.kind = config.model_type
            if self.kind not in PIXEL_STATS:
                raise ValueError(f"`vision_backbones` {name!r} is a {self.kind!r} model; the encoders known here are "
                                 f"{sorted(PIXEL_STATS)} (their pixel statistics and token layout).")  # fmt: skip
            self.image_size = image_size or config.image_size
            self.out_dim, self.patch_size = config.hidden_size, config.patch_size
            # SigLIP needs the flag for another size than its config's; DINOv2 always interpolates.
            self.interpolate = self.kind.startswith("siglip") and self.image_size != config.image_size
            mean, std = PIXEL_STATS[self.kind]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        if self.kind != "cnn":
            for parameter in self.unread_parameters():
                parameter.requires_grad_(False)

    def unread_parameters(self) -> list[nn.Parameter]:
        """The tower's parts the patch tokens read here do not depend on, frozen at build: its pooling head
        (SigLIP's `head`), DINOv2's `mask_token` (masked-image pre-training only), and with `feature_layer` k
        other than the last the blocks after k and the final norm. No loss reaches them; left trainable they
        sit in the optimizer without state (a sharded run's DCP optimizer resume refuses that) and need DDP's
        unused-parameter search."""
        model = self.model
        unread = [getattr(model, "head", None)]
        encoder = getattr(model, "encoder", None)
        layers = getattr(encoder, "layer", None) or getattr(encoder, "layers", None)
        if self.feature_layer != FEATURE_LAYER_LAST and isinstance(layers, nn.ModuleList):
            read = self.feature_layer % (len(layers) + 1)  # hidden_states[k]: the output of the first k blocks
            unread += [*layers[read:], getattr(model, "layernorm", None), getattr(model, "post_layernorm", None)]
        parameters = [p for module in unread if isinstance(module, nn.Module) for p in module.parameters()]
        mask_token = getattr(getattr(model, "embeddings", None), "mask_token", None)
        return parameters + ([mask_token] if isinstance(mask_token, nn.Parameter) else [])

    def forward(self, images: Tensor) -> Tensor:
        if images.shape[-2:] != (self.image_size, self.image_size):
            images = F.interpolate(
                images, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False
            )
        pixels = (images - self.mean) / self.std
        if self.kind == "cnn":
            return self.model(pixels).permute(0, 2, 3, 1)  # (B, h, w, C)
        extra = {"interpolate_pos_encoding": True} if self.interpolate else {}
        if self.feature_layer == FEATURE_LAYER_LAST:
            tokens = self.model(pixel_values=pixels, **extra).last_hidden_state
        else:
            out = self.model(pixel_values=pixels, output_hidden_states=True, **extra)
            tokens = out.hidden_states[self.feature_layer]
        side = self.image_size // self.patch_size
        prefix = tokens.shape[1] - side * side  # CLS and register tokens come first (module docstring)
        if prefix < 0:
            raise ValueError(f"{self.kind}: {tokens.shape[1]} tokens for a {side} x {side} patch grid.")
        return tokens[:, prefix:].reshape(tokens.shape[0], side, side, tokens.shape[-1])


def config_to_dict(config) -> dict:
    """A transformers config as plain JSON values (what MVPConfig.backbone_configs holds)."""
    import json

    return json.loads(config.to_json_string(use_diff=False))


def config_from_dict(saved: dict):
    """The transformers config `config_to_dict` wrote (no hub)."""
    options = {k: v for k, v in saved.items() if k != "model_type"}
    return AutoConfig.for_model(saved["model_type"], **options)


PROJECTORS = ("fused_mlp", "mlp")


class VisualFeatures(nn.Module):
    """Eq. 6: f_o = MLP(Concat(encoder_1(o), encoder_2(o), ...)) per patch; grids are pooled to the first's.

    `projector`: "fused_mlp" = CogACT's (Prismatic's fused DINO-SigLIP projector) Linear(C, 4C) - GELU -
    Linear(4C, D) - GELU - Linear(D, D); "mlp" = Linear(C, D) - GELU - Linear(D, D)."""

    def __init__(self, names: tuple[str, ...], out_dim: int, projector: str = "fused_mlp",
                 feature_layer: int = FEATURE_LAYER_LAST, image_size: int | None = None,
                 saved_configs: dict[str, dict] | None = None):  # fmt: skip
        super().__init__()
        if not names:
            raise ValueError("`vision_backbones` needs at least one name.")
        if projector not in PROJECTORS:
            raise ValueError(f"`projector` must be one of {PROJECTORS}. Got {projector!r}.")
        saved = saved_configs or {}
        self.encoders = nn.ModuleList(VisionEncoder(name, feature_layer, image_size, saved.get(name)) for name in names)
        width = sum(encoder.out_dim for encoder in self.encoders)
        if projector == "fused_mlp":
            self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, out_dim), nn.GELU(),
                                     nn.Linear(out_dim, out_dim))  # fmt: skip
        else:
            self.mlp = nn.Sequential(nn.Linear(width, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim))

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B, h, w, D)."""
        grids = [encoder(images) for encoder in self.encoders]
        h, w = grids[0].shape[1:3]
        grids = [g if g.shape[1:3] == (h, w) else adaptive_pool_grid(g, (h, w)) for g in grids]
        return self.mlp(torch.cat(grids, dim=-1))


def adaptive_pool_grid(grid: Tensor, size: tuple[int, int]) -> Tensor:
    """Adaptive average pooling of a token grid (B, h, w, C) -> (B, size[0], size[1], C)."""
    return F.adaptive_avg_pool2d(grid.permute(0, 3, 1, 2), size).permute(0, 2, 3, 1)


def language_model_config(name: str, saved_config: dict | None = None):
    """The LM's transformers config: the saved one, the preset's, or the hub / local folder's (no weights)."""
    _check_name("language_model", name, LM_PRESETS)
    if saved_config is not None or name in LM_PRESETS:
        return config_from_dict(saved_config if saved_config is not None else LM_PRESETS[name])
    with reading_from_hub(name, "--policy.language_model"):
        return AutoConfig.from_pretrained(name)


def build_backbones(config) -> tuple[nn.Module, VisualFeatures]:
    """The LM and the fused visual features (eq. 6) of an `mvp` / `vla_ext_oft` config, with
    `config.backbone_configs` completed by the configs of the backbones built from the hub (names with "/"), so
    that a checkpoint rebuilds them without the hub (MVPConfig.backbone_configs)."""
    saved = config.backbone_configs
    language_model = build_language_model(config.language_model, saved.get(config.language_model))
    visual = VisualFeatures(tuple(config.vision_backbones), language_model.config.hidden_size, config.projector,
                            config.vision_feature_layer, config.vision_image_size, saved)  # fmt: skip
    hub = {config.language_model: language_model.config} if "/" in config.language_model else {}
    hub |= {name: encoder.model.config for name, encoder in zip(config.vision_backbones, visual.encoders, strict=True)
            if "/" in name}  # fmt: skip
    config.backbone_configs = {**{name: config_to_dict(c) for name, c in hub.items()}, **saved}
    return language_model, visual


def build_language_model(name: str, saved_config: dict | None = None) -> nn.Module:
    """The causal LM's base model (no LM head): we read hidden states and feed `inputs_embeds`. A hub
    LlamaForCausalLM checkpoint loads into it (transformers strips the `model.` prefix); `saved_config` builds
    it without weights and without the hub (see the module docstring). It attends with torch's SDPA; a pass
    that returns attention weights switches to eager attention for itself (`eager_attention`)."""
    _check_name("language_model", name, LM_PRESETS)
    if name in LM_PRESETS or saved_config is not None:
        saved = saved_config if saved_config is not None else LM_PRESETS[name]
        config = config_from_dict(saved)
        config._attn_implementation = "sdpa"  # noqa: SLF001
        return AutoModel.from_config(config)
    with reading_from_hub(name, "--policy.language_model"):
        return AutoModel.from_pretrained(name, attn_implementation="sdpa")


@contextmanager
def eager_attention(model: nn.Module, enabled: bool = True) -> Iterator[None]:
    """Eager attention inside the block (SDPA returns no attention weights), the model's own after it."""
    previous = model.config._attn_implementation  # noqa: SLF001
    if enabled:
        model.set_attn_implementation("eager")
    try:
        yield
    finally:
        if enabled:
            model.set_attn_implementation(previous)
