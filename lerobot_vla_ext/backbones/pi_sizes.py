"""Backbone sizes for pi0-family models beyond LeRobot's two Gemma variants.

LeRobot's `PaliGemmaWithExpertModel.__init__` builds PaliGemma from two named Gemma variants and hard-codes
the rest: SigLIP so400m (27 layers, width 1152, 14 px patches), a 2048-wide projection and the 257,152-token
PaliGemma vocabulary. Tests and CPU runs need the same architecture at a few hundred thousand parameters, so
this module owns only that config building:

- `PiSizeFields`: the config fields that carry our sizes beside LeRobot's own (`paligemma_variant` and
  `action_expert_variant` stay LeRobot's names, so LeRobot's `__post_init__` runs unchanged);
- `gemma_config(name)`: LeRobot's "gemma_2b" / "gemma_300m", or one of `GEMMA_VARIANTS` below;
- `paligemma_hf_config(...)` / `expert_hf_config(...)`: the transformers configs LeRobot builds, with the
  vision tower and vocabulary as parameters (for LeRobot's own sizes they equal LeRobot's, field by field:
  tests/test_tiny.py checks that on the meta device);
- `ConfigurablePaliGemmaWithExpert` (pi0.5) / `ConfigurablePI0PaliGemmaWithExpert` (pi0): LeRobot's modules,
  constructed from those configs. Every method (forward, embedding, precision, freezing) is LeRobot's.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass

import torch
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.modeling_pi0 import PaliGemmaWithExpertModel as PI0PaliGemmaWithExpertModel
from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPaliGemma
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.modeling_pi05 import GemmaConfig, PaliGemmaWithExpertModel, get_gemma_config
from lerobot.policies.pi_gemma import (
    PaliGemmaForConditionalGenerationWithPiGemma,
    PiGemmaForCausalLM,
    PiGemmaModel,
    layernorm_forward,
)
from torch import Tensor, nn
from transformers.models.auto import CONFIG_MAPPING

from lerobot_vla_ext.backbones.joint_layers import PrefixTransform, pair_layers
from lerobot_vla_ext.backbones.tokenizers import PALIGEMMA_TOKENIZER, PALIGEMMA_VOCAB_SIZE, check_tokenizer_name
from lerobot_vla_ext.checks import ConfigError, check_choice, check_number

logger = logging.getLogger(__name__)

LEROBOT_GEMMA_VARIANTS = ("gemma_2b", "gemma_300m")

# All variants keep LeRobot's 8 query heads and 1 key-value head (`compute_layer_complete` reshapes the joint
# attention output with a literal 8), and a VLM / expert pair must share depth and head_dim (joint attention).
GEMMA_VARIANTS: dict[str, GemmaConfig] = {
    "gemma_tiny": GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8),
    "gemma_tiny_expert": GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8),
    "gemma_small": GemmaConfig(width=128, depth=4, mlp_dim=256, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_small_expert": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
}


@dataclass(frozen=True)
class VisionVariant:
    """SigLIP sizes (patches of `patch_size` px; image_size / patch_size squared image tokens)."""

    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    patch_size: int


VISION_VARIANTS: dict[str, VisionVariant] = {
    # What LeRobot builds (PaliGemma's SigLIP so400m default with LeRobot's intermediate size 4304).
    "siglip_so400m": VisionVariant(1152, 27, 16, 4304, 14),
    "siglip_tiny": VisionVariant(32, 1, 2, 64, 8),
    "siglip_small": VisionVariant(64, 2, 4, 128, 8),
}


def gemma_config(variant: str) -> GemmaConfig:
    """LeRobot's Gemma variants by LeRobot's own table, the project's from `GEMMA_VARIANTS`."""
    if variant in LEROBOT_GEMMA_VARIANTS:
        return get_gemma_config(variant)
    check_choice("variant", variant, (*LEROBOT_GEMMA_VARIANTS, *GEMMA_VARIANTS))
    return GEMMA_VARIANTS[variant]


def check_architecture(vlm_name: str, expert_name: str, vision_variant: str) -> None:
    """Raise on unknown names and on VLM / expert pairs joint attention cannot run."""
    check_choice("--policy.paligemma_size", vlm_name, (*LEROBOT_GEMMA_VARIANTS, *GEMMA_VARIANTS))
    check_choice("--policy.action_expert_size", expert_name, (*LEROBOT_GEMMA_VARIANTS, *GEMMA_VARIANTS))
    check_choice("--policy.vision_variant", vision_variant, VISION_VARIANTS)
    vlm, expert = gemma_config(vlm_name), gemma_config(expert_name)
    for name in ("depth", "head_dim", "num_heads", "num_kv_heads"):
        if getattr(vlm, name) != getattr(expert, name):
            raise ConfigError(
                f"The VLM {vlm_name!r} and the action expert {expert_name!r} must share {name} (joint attention): "
                f"{getattr(vlm, name)} != {getattr(expert, name)}."
            )
    if vlm.num_heads != 8:
        raise ConfigError(f"LeRobot's joint attention needs 8 query heads; {vlm_name!r} has {vlm.num_heads}.")


def paligemma_hf_config(
    vlm: GemmaConfig, vision_variant: str, vocab_size: int, image_size: int, use_adarms: bool
) -> object:
    """The PaliGemma config `PaliGemmaWithExpertModel.__init__` builds, with vision tower and vocab as inputs."""
    vision = VISION_VARIANTS[vision_variant]
    config = CONFIG_MAPPING["paligemma"]()
    config._vocab_size = vocab_size  # noqa: SLF001
    config.image_token_index = vocab_size
    text = config.text_config
    text.hidden_size, text.intermediate_size = vlm.width, vlm.mlp_dim
    text.num_attention_heads, text.head_dim = vlm.num_heads, vlm.head_dim
    text.num_hidden_layers, text.num_key_value_heads = vlm.depth, vlm.num_kv_heads
    text.hidden_activation, text.dtype, text.vocab_size = "gelu_pytorch_tanh", "float32", vocab_size
    text.use_adarms, text.adarms_cond_dim = use_adarms, vlm.width if use_adarms else None
    visual = config.vision_config
    visual.image_size, visual.intermediate_size = image_size, vision.intermediate_size
    if vision_variant != "siglip_so400m":  # LeRobot leaves these at PaliGemma's SigLIP defaults
        visual.hidden_size, visual.num_hidden_layers = vision.hidden_size, vision.num_hidden_layers
        visual.num_attention_heads, visual.patch_size = vision.num_attention_heads, vision.patch_size
    visual.projection_dim = vlm.width  # LeRobot: 2048 = gemma_2b's width; the projector feeds the text model
    visual.projector_hidden_act, visual.dtype = "gelu_fast", "float32"
    return config


def expert_hf_config(expert: GemmaConfig, vocab_size: int, use_adarms: bool) -> object:
    """The action expert's Gemma config, as LeRobot builds it."""
    return CONFIG_MAPPING["gemma"](
        head_dim=expert.head_dim,
        hidden_size=expert.width,
        intermediate_size=expert.mlp_dim,
        num_attention_heads=expert.num_heads,
        num_hidden_layers=expert.depth,
        num_key_value_heads=expert.num_kv_heads,
        vocab_size=vocab_size,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=use_adarms,
        adarms_cond_dim=expert.width if use_adarms else None,
    )


class ConfigurableSizesMixin:
    """`__init__` of LeRobot's PaliGemmaWithExpertModel (pi0's or pi0.5's), built from `paligemma_hf_config` /
    `expert_hf_config`: same parameter names as LeRobot's (so checkpoints load either way); only the sizes LeRobot
    hard-codes become arguments.

    One addition: `joint_layers`, the VLM / expert layer pairs as modules (backbones/joint_layers.py), the FSDP2
    wrap units of the pi types. The joint prefix + suffix pass runs through them (`joint_forward`, LeRobot's
    joint branch of `PaliGemmaWithExpertModel.forward` with each layer called as a module); the prefix-only and
    suffix-only passes, embedding, precision and freezing are LeRobot's.
    """

    compute_layer: staticmethod  # the base's module-level `compute_layer_complete`

    def __init__(
        self,
        vlm_config: GemmaConfig,
        action_expert_config: GemmaConfig,
        vision_variant: str = "siglip_so400m",
        vocab_size: int = PALIGEMMA_VOCAB_SIZE,
        use_adarms: tuple[bool, bool] = (False, True),
        precision: torch.dtype = torch.bfloat16,
        image_size: int = 224,
        freeze_vision_encoder: bool = False,
        train_expert_only: bool = False,
    ):
        nn.Module.__init__(self)  # LeRobot's __init__ would build the hard-coded sizes
        self.freeze_vision_encoder = freeze_vision_encoder
        self.train_expert_only = train_expert_only
        vlm_hf = paligemma_hf_config(vlm_config, vision_variant, vocab_size, image_size, use_adarms[0])
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_hf)
        self.gemma_expert = PiGemmaForCausalLM(config=expert_hf_config(action_expert_config, vocab_size, use_adarms[1]))
        self.gemma_expert.model.embed_tokens = None
        self.precision = precision  # read by LeRobot's vision autocast at inference (`_vision_autocast`)
        self.joint_layers = pair_layers(self.paligemma.model.language_model, self.gemma_expert.model,
                                        type(self).compute_layer)  # fmt: skip
        self.to_bfloat16_for_selected_params(precision)
        self._set_requires_grad()

    def train(self, mode: bool = True):
        """LeRobot's, with the frozen VLM's layers in eval mode too (`paligemma.eval()` reaches them only through
        their pairs)."""
        super().train(mode)
        if self.train_expert_only:
            for pair in self.joint_layers:
                pair.layers[0].eval()
        return self

    def joint_forward(self, inputs_embeds: list[Tensor], attention_mask: Tensor, position_ids: Tensor,
                      adarms_cond: list[Tensor | None] | None, options: dict,
                      prefix_transforms: dict[int, PrefixTransform] | None = None):  # fmt: skip
        """LeRobot's joint prefix + suffix branch of `forward` (pi0's and pi0.5's alike): each layer pair, then
        the final norms, with gradient checkpointing where LeRobot applies it. `prefix_transforms` maps a layer
        index to a transform of the prefix stream entering it (GF-VLA's gate). Returns ([prefix, suffix], None)."""
        adarms_cond = [None, None] if adarms_cond is None else adarms_cond
        transforms = prefix_transforms or {}
        checkpointing = self.training and (getattr(self.gemma_expert.model, "gradient_checkpointing", False) or
                                           getattr(self, "gradient_checkpointing", False))  # fmt: skip
        rotary_emb = self.paligemma.model.language_model.rotary_emb
        for index, pair in enumerate(self.joint_layers):
            inputs_embeds = pair(
                inputs_embeds, attention_mask, position_ids, adarms_cond, rotary_emb=rotary_emb,
                prefix_transform=transforms.get(index), checkpoint=checkpointing, **options,
            )  # fmt: skip
        norms = (self.paligemma.model.language_model.norm, self.gemma_expert.model.norm)
        no_prefix_grads = options.get("suppress_prefix_grads", False)

        def final_norms(streams, conds):
            outputs = []
            for i, (norm, hidden, cond) in enumerate(zip(norms, streams, conds, strict=True)):
                with torch.no_grad() if i == 0 and no_prefix_grads else contextlib.nullcontext():
                    outputs.append(layernorm_forward(norm, hidden, cond)[0])
            return outputs

        if checkpointing:
            outputs = torch.utils.checkpoint.checkpoint(
                final_norms, inputs_embeds, adarms_cond, use_reentrant=False, preserve_rng_state=False
            )
        else:
            outputs = final_norms(inputs_embeds, adarms_cond)
        return outputs, None


def _is_joint(inputs_embeds) -> bool:
    return inputs_embeds is not None and inputs_embeds[0] is not None and inputs_embeds[1] is not None


class ConfigurablePaliGemmaWithExpert(ConfigurableSizesMixin, PaliGemmaWithExpertModel):
    """pi0.5's PaliGemma + action expert (adaRMS expert) with configurable sizes."""

    compute_layer = staticmethod(modeling_pi05.compute_layer_complete)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None, adarms_cond=None, *, suppress_prefix_grads: bool = False, attention_fn=None,
                norm_backend=None):  # fmt: skip
        """LeRobot's `PaliGemmaWithExpertModel.forward`; its joint branch through `joint_forward`."""
        if not _is_joint(inputs_embeds):
            return super().forward(attention_mask, position_ids, past_key_values, inputs_embeds, use_cache, adarms_cond,
                                   suppress_prefix_grads=suppress_prefix_grads, attention_fn=attention_fn,
                                   norm_backend=norm_backend)  # fmt: skip
        options = self.joint_options(suppress_prefix_grads=suppress_prefix_grads, attention_fn=attention_fn,
                                     norm_backend=norm_backend)  # fmt: skip
        return self.joint_forward(inputs_embeds, attention_mask, position_ids, adarms_cond, options)

    def joint_options(self, **call_options) -> dict:
        """pi0.5's per-layer options, as its joint loop passes them (class attributes and call arguments)."""
        return {"fp32_attention": self.fp32_joint_attention, "knowledge_insulation": self.knowledge_insulation,
                "suppress_prefix_grads": False, "attention_fn": None, "norm_backend": None, **call_options}  # fmt: skip


class ConfigurablePI0PaliGemmaWithExpert(ConfigurableSizesMixin, PI0PaliGemmaWithExpertModel):
    """pi0's PaliGemma + action expert with configurable sizes (pass `use_adarms=(False, False)`)."""

    compute_layer = staticmethod(modeling_pi0.compute_layer_complete)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None, adarms_cond=None):  # fmt: skip
        """LeRobot's pi0 `PaliGemmaWithExpertModel.forward`; its joint branch through `joint_forward`."""
        if not _is_joint(inputs_embeds):
            return super().forward(attention_mask, position_ids, past_key_values, inputs_embeds, use_cache, adarms_cond)
        return self.joint_forward(inputs_embeds, attention_mask, position_ids, adarms_cond, {})


class ConfigurablePI0FastPaliGemma(PI0FastPaliGemma):
    """pi0-FAST's PaliGemma (no action expert) with configurable sizes: LeRobot's `PI0FastPaliGemma.__init__`
    with its hard-coded vocabulary and SigLIP tower taken from `paligemma_hf_config`; forward, embedding and
    precision handling are LeRobot's."""

    def __init__(self, vlm_config: GemmaConfig, vision_variant: str = "siglip_so400m",
                 vocab_size: int = PALIGEMMA_VOCAB_SIZE, use_adarms: tuple[bool, bool] = (False, True),
                 precision: torch.dtype = torch.bfloat16, image_size: int = 224):  # fmt: skip
        nn.Module.__init__(self)  # LeRobot's __init__ would build the hard-coded sizes
        config = paligemma_hf_config(vlm_config, vision_variant, vocab_size, image_size, use_adarms[0])
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=config)
        if use_adarms[0]:  # as LeRobot: the language model becomes PI Gemma (adaRMS)
            del self.paligemma.model.language_model
            self.paligemma.model.language_model = PiGemmaModel(self.paligemma.config.text_config)
        self.to_bfloat16_for_selected_params(precision)


@dataclass
class PiSizeFields:
    """Sizes of a pi0 / pi0.5 config beyond LeRobot's (mixed in before PI0Config / PI05Config in the bases)."""

    # The VLM / action expert size: None = that of LeRobot's `paligemma_variant` / `action_expert_variant`
    # (gemma_2b / gemma_300m); or one of GEMMA_VARIANTS ("gemma_tiny" + "gemma_tiny_expert", "gemma_small" +
    # "gemma_small_expert"). The pair must share depth and head_dim (joint attention).
    paligemma_size: str | None = None
    action_expert_size: str | None = None
    # SigLIP tower: "siglip_so400m" (LeRobot's) or "siglip_tiny" / "siglip_small" (8 px patches).
    vision_variant: str = "siglip_so400m"
    # The prompt's tokenizer is LeRobot's `text_tokenizer_name` (its PaliGemma tokenizer by default), or
    # "lerobot_vla_ext/byte-tokenizer" (offline, 260 tokens; the language embedding then has 260 rows instead
    # of PaliGemma's 257,152). `tokenizer_name` is its name in our 0.1.0 (LeRobot 0.6.1 had no such field), kept
    # so that 0.1.0 configs load: a value is moved to `text_tokenizer_name` with a warning, and refused when
    # `text_tokenizer_name` names another tokenizer. Saved configs carry `text_tokenizer_name` only.
    tokenizer_name: str | None = None

    @property
    def vlm_size(self) -> str:
        return self.paligemma_size or self.paligemma_variant

    @property
    def expert_size(self) -> str:
        return self.action_expert_size or self.action_expert_variant

    @property
    def vlm_gemma(self) -> GemmaConfig:
        """The VLM's Gemma sizes (width, depth, heads, ...)."""
        return gemma_config(self.vlm_size)

    @property
    def expert_gemma(self) -> GemmaConfig:
        return gemma_config(self.expert_size)

    def sizes_description(self) -> str:
        return f"{self.vlm_size} + {self.expert_size}, {self.vision_variant}, tokenizer {self.text_tokenizer_name}"


def check_pi_config(config) -> None:
    """Our fields of a `PiSizeFields` config, and LeRobot's checks of the same fields first with messages that
    name the flag (LeRobot's own `__post_init__` runs after this, so a check a LeRobot release adds still runs)."""
    for name in ("paligemma_variant", "action_expert_variant"):
        check_choice(f"--policy.{name}", getattr(config, name), LEROBOT_GEMMA_VARIANTS)
    for name in ("paligemma_size", "action_expert_size"):
        if getattr(config, name) is not None:
            check_choice(f"--policy.{name}", getattr(config, name), GEMMA_VARIANTS)
    for name in ("chunk_size", "n_action_steps", "num_inference_steps", "tokenizer_max_length", "max_state_dim",
                 "max_action_dim"):  # fmt: skip
        check_number(f"--policy.{name}", getattr(config, name), 1, integer=True)
    if config.n_action_steps > config.chunk_size:
        raise ConfigError(
            f"`--policy.n_action_steps` ({config.n_action_steps}) cannot be greater than `--policy.chunk_size` "
            f"({config.chunk_size})."
        )
    dtypes = {torch.bfloat16: "bfloat16", torch.float32: "float32"}  # LeRobot 0.7 parses the flag into a torch.dtype
    if config.dtype not in dtypes:
        raise ConfigError(f"`--policy.dtype` must be one of {sorted(dtypes.values())}. Got {config.dtype!r}.")
    check_number("--policy.optimizer_grad_clip_norm (0 = no clipping)", config.optimizer_grad_clip_norm, 0)
    for name in ("optimizer_lr", "scheduler_decay_lr"):
        check_number(f"--policy.{name}", getattr(config, name), 0, low_open=name == "optimizer_lr")
    for name in ("scheduler_warmup_steps", "scheduler_decay_steps"):
        check_number(f"--policy.{name}", getattr(config, name), 0, integer=True)
    check_architecture(config.vlm_size, config.expert_size, config.vision_variant)
    if config.tokenizer_name is not None:
        if config.text_tokenizer_name not in (PALIGEMMA_TOKENIZER, config.tokenizer_name):
            raise ConfigError(
                f"--policy.tokenizer_name={config.tokenizer_name} and --policy.text_tokenizer_name="
                f"{config.text_tokenizer_name} name two tokenizers: tokenizer_name is 0.1.0's name of LeRobot's "
                "text_tokenizer_name; give --policy.text_tokenizer_name only."
            )
        logger.warning("--policy.tokenizer_name=%s is read as LeRobot's --policy.text_tokenizer_name (its name "
                       "since LeRobot 0.7); pass that flag instead.", config.tokenizer_name)  # fmt: skip
        config.text_tokenizer_name, config.tokenizer_name = config.tokenizer_name, None
    check_tokenizer_name(config.text_tokenizer_name, "--policy.text_tokenizer_name")
    if len(config.image_resolution) != 2 or config.image_resolution[0] != config.image_resolution[1]:
        raise ConfigError(
            f"`--policy.image_resolution` must be square [n, n] (PaliGemma). Got {config.image_resolution}."
        )
    check_number("--policy.image_resolution", config.image_resolution[0], 8, integer=True)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
