"""`vla_ext_oft`: the OpenVLA-OFT-style model (configuration_vla_ext_oft.py) and its LeRobot policy.

Batch contract (training and inference alike; OFT uses no history):
    "observation.images.<cam>": (B, 3, H, W) in [0, 1]
    "observation.state": (B, S) normalized (only with `use_proprio`)
    "observation.language.tokens" / "...attention_mask": (B, L) the prompt, right-padded
    "action": (B, N, A) normalized, "action_is_pad": (B, N)     (training)

The LM sees the whole sequence in one pass (`sequence_layout`):
    "oft":   [BOS | patches of every camera | (proprio) | the prompt's other tokens | N x A action slots | EOS]
    "slots": [patches of every camera | prompt | (proprio) | N x A action slots]
The slots' input embeddings are zero, each slot has its own position, and `attention_mode` sets who attends to
whom. The L1-regression head reads N x A last hidden states and outputs the whole chunk at once: under "oft"
those at the position before each slot (the last real prompt token, then slots 0 .. N x A - 2), as OFT's
training and inference slice them; under "slots" the slots' own.
"""


import contextvars
import logging
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn

from lerobot_vla_ext.adapters import PeftDefaults, backbone_adapter_targets, fully_trained_towers
from lerobot_vla_ext.backbones.mvp_encoders import build_backbones
from lerobot_vla_ext.backbones.vlm_layers import run_vlm_layers
from lerobot_vla_ext.build_notes import after_build, before_build
from lerobot_vla_ext.cards import CardMixin
from lerobot_vla_ext.checkpoints import checkpoint_config, keep_saved_backbone_configs, reading_checkpoint
from lerobot_vla_ext.checks import ConfigError, check_finite_loss, check_training_dataset, require_extra
from lerobot_vla_ext.observations import check_inference_batch
from lerobot_vla_ext.sharding import declare_wrap_units, repeated_blocks

from .configuration_vla_ext_oft import VLAExtOFTConfig

logger = logging.getLogger(__name__)


class ResidualBlock(nn.Module):
    """x + ReLU(Linear(LayerNorm(x))): a block of OFT's MLPResNet."""

    def __init__(self, width: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class L1RegressionHead(nn.Module):
    """OFT's action head: per chunk step, the A slots' hidden states (A x d, concatenated) -> the A-D action."""

    def __init__(self, width: int, action_dim: int, hidden_dim: int, blocks: int):
        super().__init__()
        self.action_dim = action_dim
        self.norm_in = nn.LayerNorm(action_dim * width)
        self.fc_in = nn.Linear(action_dim * width, hidden_dim)
        self.blocks = nn.Sequential(*(ResidualBlock(hidden_dim) for _ in range(blocks)))
        self.norm_out = nn.LayerNorm(hidden_dim)
        self.fc_out = nn.Linear(hidden_dim, action_dim)

    def forward(self, slots: Tensor) -> Tensor:
        """(B, N x A, d) slot states -> (B, N, A) actions."""
        steps = slots.reshape(slots.shape[0], -1, self.action_dim * slots.shape[-1])
        hidden = self.blocks(torch.relu(self.fc_in(self.norm_in(steps))))
        return self.fc_out(self.norm_out(hidden))


# SigLIP's attention-pooling head in a SiglipVisionModel: `head.` (transformers 5.22), `vision_model.head.` before
UNUSED_HEADS = ("head.", "vision_model.head.")


def add_lora(module: nn.Module, rank: int, alpha: float, dropout: float) -> None:
    """LoRA (peft, Gaussian init as OFT's) on every nn.Linear of `module` but SigLIP's attention-pooling head,
    which the patch features never reach; only the adapters stay trainable."""
    require_extra("peft", "oft", "LoRA fine-tuning (--policy.lora_rank > 0; 0 = full fine-tuning)")
    from peft import LoraConfig, inject_adapter_in_model

    targets = [name for name, child in module.named_modules()
               if isinstance(child, nn.Linear) and not name.startswith(UNUSED_HEADS)]  # fmt: skip
    narrowest = min(min(module.get_submodule(t).in_features, module.get_submodule(t).out_features) for t in targets)
    if rank > narrowest:  # a rank above a layer's width is no low-rank adapter (and its A and B are huge)
        raise ConfigError(
            f"--policy.lora_rank={rank} exceeds the narrowest adapted layer's width ({narrowest}, "
            f"{type(module).__name__}); use a rank in [1, {narrowest}], or 0 for full fine-tuning."
        )
    lora = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=targets,
                      init_lora_weights="gaussian")  # fmt: skip
    inject_adapter_in_model(lora, module)
    for name, parameter in module.named_parameters():
        parameter.requires_grad = "lora_" in name


@dataclass
class OFTSequence:
    """One parallel-decoding pass's input: embeddings (B, T, d), pad mask (B, T), 4-D additive attention mask,
    position ids (counted over real tokens), the number of perception tokens (those SWOL compares), the index
    of the first action slot, and where the image patches are."""

    embeddings: Tensor
    pad: Tensor
    mask_4d: Tensor
    positions: Tensor
    perception: int
    slot_start: int
    image_tokens: slice


# Set while a checkpoint of ours loads: its file holds every weight, so an `openvla_path` is not read again.
RESTORING = contextvars.ContextVar("vla_ext_oft_restoring", default=False)


def center_crop_resized(images: Tensor, side: float) -> Tensor:
    """The centre crop of `side` x each image side, resized back to the image's size: (B, 3, H, W) -> same."""
    import torch.nn.functional as F

    height, width = images.shape[-2:]
    crop_h, crop_w = round(height * side), round(width * side)
    top, left = (height - crop_h) // 2, (width - crop_w) // 2
    crop = images[..., top : top + crop_h, left : left + crop_w]
    return F.interpolate(crop, size=(height, width), mode="bilinear", align_corners=False, antialias=True)


class OFTModel(nn.Module):
    def __init__(self, config: VLAExtOFTConfig):
        super().__init__()
        self.config = config
        openvla = None
        if config.openvla_path is not None and not RESTORING.get():
            from lerobot_vla_ext.backbones.openvla import backbone_configs, read_openvla

            openvla = read_openvla(config.openvla_path)
            names = (*config.vision_backbones, config.language_model)
            config.backbone_configs = {**config.backbone_configs,
                                       **dict(zip(names, backbone_configs(openvla), strict=True))}  # fmt: skip
        self.language_model, self.visual = build_backbones(config)  # the LM and the fused patch features
        eos = self.language_model.config.eos_token_id
        self.eos_token_id = eos[0] if isinstance(eos, list | tuple) else eos
        width = self.language_model.config.hidden_size
        self.action_dim = config.action_feature.shape[0]
        self.num_slots = config.chunk_size * self.action_dim
        self.proprio = None
        if config.use_proprio:  # OFT's ProprioProjector
            state_dim = config.robot_state_feature.shape[0]
            self.proprio = nn.Sequential(nn.Linear(state_dim, width), nn.GELU(), nn.Linear(width, width))
        hidden = config.action_head_hidden_dim or width
        self.action_head = L1RegressionHead(width, self.action_dim, hidden, config.action_head_blocks)
        if openvla is not None:  # before LoRA, which renames the linear layers' weights
            from lerobot_vla_ext.backbones.openvla import load_openvla_weights

            load_openvla_weights(self, openvla)
        if config.lora_rank:
            towers = [encoder.model for encoder in self.visual.encoders if encoder.kind != "cnn"]
            projector = [self.visual.mlp] if config.lora_targets == "all_linear" else []  # OFT's all-linear
            for module in (self.language_model, *towers, *projector):  # a CNN preset is not pretrained: in full
                add_lora(module, config.lora_rank, config.lora_scale_alpha, config.lora_dropout)

    def embed(self, images: list[Tensor], tokens: Tensor, token_mask: Tensor, state: Tensor | None) -> OFTSequence:
        """The LM's input in the layout `config.sequence_layout` names (OFTSequence)."""
        patches = [self.visual(camera).flatten(1, 2) for camera in images]  # (B, h w, d) per camera
        language = self.language_model.get_input_embeddings()(tokens)
        batch, width, device = language.shape[0], language.shape[-1], language.device
        real = token_mask.bool()

        def ones(count: int) -> Tensor:
            return torch.ones(batch, count, dtype=torch.bool, device=device)

        proprio = [] if self.proprio is None else [self.proprio(state).unsqueeze(1)]
        n_patches = sum(part.shape[1] for part in patches)
        if self.config.sequence_layout == "oft":  # [BOS, patches, proprio, prompt, slots, EOS]
            parts = [language[:, :1], *patches, *proprio, language[:, 1:]]
            masks = [real[:, :1], ones(n_patches + len(proprio)), real[:, 1:]]
            image_tokens = slice(1, 1 + n_patches)
        else:  # "slots": [patches, prompt, proprio, slots]
            parts = [*patches, language, *proprio]
            masks = [ones(n_patches), real, ones(len(proprio))]
            image_tokens = slice(0, n_patches)
        slot_start = sum(part.shape[1] for part in parts)
        perception = slot_start - (0 if self.config.sequence_layout == "oft" else len(proprio))
        tail = [language.new_zeros(batch, self.num_slots, width)]  # the empty action embeddings
        if self.config.sequence_layout == "oft" and self.eos_token_id is not None:  # OFT's stop token
            eos = torch.full((batch, 1), self.eos_token_id, dtype=torch.long, device=device)
            tail.append(self.language_model.get_input_embeddings()(eos))
        embeddings = torch.cat([*parts, *tail], dim=1)
        pad = torch.cat([*masks, ones(embeddings.shape[1] - slot_start)], dim=1)
        blocks = torch.zeros_like(pad, dtype=torch.long)  # "bidirectional": one block, all attend to all
        if self.config.attention_mode == "causal_prefix":  # causal perception, then one block that sees all
            blocks[:, : perception + 1] = 1
        mask_4d = prepare_attention_masks_4d(make_att_2d_masks(pad, blocks), dtype=embeddings.dtype)
        return OFTSequence(embeddings, pad, mask_4d, pad.cumsum(dim=1) - 1, perception, slot_start, image_tokens)

    def head_positions(self, sequence: OFTSequence) -> Tensor:
        """(B, N x A) indices of the hidden states the head reads (module docstring)."""
        slots = torch.arange(self.num_slots, device=sequence.pad.device) + sequence.slot_start
        slots = slots.expand(sequence.pad.shape[0], -1)
        if self.config.sequence_layout != "oft":
            return slots
        # OFT: the position before each slot; before the first, the last real token (the prompt is right-padded)
        real = sequence.pad[:, : sequence.slot_start]
        before = torch.arange(sequence.slot_start, device=slots.device).expand_as(real)
        last_real = torch.where(real, before, -1).max(dim=1).values
        return torch.cat([last_real[:, None], slots[:, :-1]], dim=1)

    def forward(self, images: list[Tensor], tokens: Tensor, token_mask: Tensor, state: Tensor | None) -> Tensor:
        """The chunk (B, N, A), normalized, from one parallel-decoding pass."""
        sequence = self.embed(images, tokens, token_mask, state)
        lm = self.language_model
        hidden = lm.norm(run_vlm_layers(lm, sequence.embeddings, 0, len(lm.layers), sequence.mask_4d,
                                        sequence.positions))  # fmt: skip
        index = self.head_positions(sequence)
        read = hidden.gather(1, index[..., None].expand(-1, -1, hidden.shape[-1]))
        return self.action_head(read)


class VLAExtOFTPolicy(PeftDefaults, CardMixin, PreTrainedPolicy):
    config_class = VLAExtOFTConfig
    name = "vla_ext_oft"
    # FSDP2 wrap units (`--parallelism.dp_shard`): resolved from the built model in __init__, the repeated blocks
    # of its towers and LM (DINOv2 with or without registers, SigLIP, Llama), see lerobot_vla_ext/sharding.py.
    # The action queue `select_action` serves from, for LeRobot's drop_queued_actions / count_queued_actions.
    _action_queue_attrs: ClassVar[tuple[str, ...]] = ("_queue",)

    def __init__(self, config: VLAExtOFTConfig, dataset_meta=None, dataset_stats=None, **kwargs):
        super().__init__(config)
        self.tag_for_the_hub(config)
        before_build(config)
        check_training_dataset(config, dataset_meta)
        config.validate_features()
        self.config = config
        self.model = OFTModel(config)
        declare_wrap_units(self, repeated_blocks(self.model))
        self.to(config.device)
        self.reset()
        after_build(config, self)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """PreTrainedPolicy's loading; a user's config takes the checkpoint's backbone configs (as `mvp`)."""
        with reading_checkpoint(pretrained_name_or_path):
            saved = checkpoint_config(pretrained_name_or_path, kwargs.get("revision")) or {}
            if saved and "sequence_layout" not in saved:  # saved before the field: trained in the layout "slots"
                if config is None:
                    from lerobot.configs import PreTrainedConfig

                    config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, revision=kwargs.get("revision"))
                config.sequence_layout = "slots"
                logger.info("%s was saved before `sequence_layout` existed: it is read in the layout it was "
                            "trained in, \"slots\".", pretrained_name_or_path)  # fmt: skip
            if config is not None:
                keep_saved_backbone_configs(config, pretrained_name_or_path, kwargs.get("revision"))
            restoring = RESTORING.set(True)
            try:
                return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
            finally:
                RESTORING.reset(restoring)

    def adapter_targets(self) -> str:
        """`--peft` adapters where OFT's own LoRA goes: every linear layer of the LM and of the towers, and of the
        projector under `lora_targets="all_linear"`."""
        return backbone_adapter_targets(self, projector=self.config.lora_targets == "all_linear")

    def trained_in_full(self) -> list[str]:
        """Under `--peft`, what OFT trains in full beside its LoRA: the proprio projector and the action head, the
        projector unless `lora_targets="all_linear"` adapts it (and a CNN tower, which is not pretrained)."""
        projector = [] if self.config.lora_targets == "all_linear" else ["model.visual.mlp"]
        proprio = ["model.proprio"] if self.model.proprio is not None else []
        return [*projector, *proprio, "model.action_head", *fully_trained_towers(self)]

    def _validate_peft_config(self, peft_config) -> None:
        if self.config.lora_rank:
            raise ConfigError(
                f"--peft with --policy.lora_rank={self.config.lora_rank}: the policy already carries OFT's own LoRA "
                "adapters; use one of the two: --policy.lora_rank=0 with --peft (LeRobot's adapter checkpoints), "
                "or OFT's LoRA without --peft."
            )
        if not self.config.pretrained_path and self.config.openvla_path:
            raise ConfigError(
                f"--peft needs --policy.pretrained_path (LeRobot rebuilds an adapter's base from it), and "
                f"--policy.openvla_path={self.config.openvla_path} is not a LeRobot checkpoint: write one with "
                f"`lerobot-vla-convert --policy.type={self.name} --policy.openvla_path={self.config.openvla_path} "
                "--policy.lora_rank=0 --convert_to=DIR <dataset flags>` and train with --policy.pretrained_path=DIR."
            )
        super()._validate_peft_config(peft_config)

    def get_optim_params(self):
        """The trainable parameters: LoRA adapters, the projector (unless `lora_targets="all_linear"` adapts it),
        proprio projector and action head (all of them with `lora_rank=0`)."""
        return [parameter for parameter in self.parameters() if parameter.requires_grad]

    def reset(self):
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    def _chunk(self, batch: dict[str, Tensor]) -> Tensor:
        state = batch[OBS_STATE] if self.config.use_proprio else None
        images = [batch[key] for key in self.config.image_features]
        if self.config.inference_center_crop is not None and not self.training:  # OFT's evaluation crop
            images = [center_crop_resized(image, self.config.inference_center_crop) for image in images]
        return self.model(images, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """OFT's L1 loss between the predicted and the true normalized chunk, over the real (not padded) steps:
        the mean over every real element ("mean"), or each sample's mean ("none", (B,))."""
        prediction = self._chunk(batch)
        target = batch[ACTION]
        pad = batch.get(f"{ACTION}_is_pad")
        real = torch.ones(target.shape[:2], device=target.device) if pad is None else (~pad.bool()).float()
        if self.config.drop_incomplete_chunks:  # OFT drops a chunk that runs past its episode's end
            real = real * real.all(dim=1, keepdim=True)
        error = (prediction - target).abs().mean(dim=-1) * real  # (B, N)
        if reduction == "none":
            per_sample = error.sum(dim=1) / real.sum(dim=1).clamp(min=1)
            output = {"loss": per_sample.mean().item(), "l1_loss": per_sample.mean().item()}
            check_finite_loss(self, output)
            return per_sample, output
        loss = error.sum() / real.sum().clamp(min=1)
        output = {"loss": loss.item(), "l1_loss": loss.item()}
        check_finite_loss(self, output)
        return loss, output

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        check_inference_batch(batch, self.config.input_features, self.config.type)
        self.eval()
        return self._chunk(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action (B, A) from the queue, which is refilled with the first `n_action_steps` of a new chunk."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()
