"""`vla_ext_oft`: an OpenVLA-OFT-style policy (Kim, Finn, Liang 2025, arXiv 2502.19645) from transformers parts.

OFT fine-tunes OpenVLA (Prismatic: DINOv2 + SigLIP fused patch features projected into Llama-2 7B) with
parallel decoding: chunk x action_dim empty action embeddings are appended to the prompt and decoded in one
forward pass with bidirectional attention; an MLP regresses the continuous actions from their last hidden
states with an L1 loss; proprio is projected in as one more token. The defaults are OFT's as SWOL used it
(SWOL's Table 6: LoRA rank 32, lr 5e-4, batch 32, chunk 10 for CALVIN, 224 px, no FiLM, no proprio for CALVIN)
and those of the OFT code base for what Table 6 leaves out (LoRA alpha min(rank, 16), dropout 0, Gaussian
LoRA init, AdamW with torch's defaults, lr x 0.1 after 100k steps, q01 / q99 normalization, no gradient
clipping). The backbones are shared with `mvp` (lerobot_vla_ext/backbones/mvp_encoders.py): hub names, local
folders laid out as hub models, or the tiny presets; or, as OFT does, all of them from an OpenVLA checkpoint
(`openvla_path`, the paper configs' start). Tiny CPU presets are in configs/.
"""

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.schedules import StepDecaySchedulerConfig

ATTENTION_MODES = ("bidirectional", "causal_prefix")
LORA_TARGETS = ("backbones", "all_linear")
SEQUENCE_LAYOUTS = ("oft", "slots")
# OpenVLA's prompt, with the space after "Out:" that OFT trains on: Llama-2 writes it as the empty "▁" token
# (id 29871), from whose position OFT reads the first action, and OFT's inference appends 29871 when the prompt
# lacks it "to match the inputs seen at training time" (openvla-oft `prismatic/extern/hf/modeling_prismatic.py`).
OPENVLA_PROMPT = "In: What action should the robot take to {task}?\nOut: "


@PreTrainedConfig.register_subclass("vla_ext_oft")
@dataclass
class VLAExtOFTConfig(PreTrainedConfig):
    # What the saved processors depend on (see VLAExtPI0Config.processor_fields).
    processor_fields: ClassVar[tuple[str, ...]] = (
        "tokenizer_name", "tokenizer_max_length", "prompt_template", "clip_normalized", "raw_action_dims",
        "zero_constant_dims",
    )  # fmt: skip

    n_obs_steps: int = 1
    chunk_size: int = 10  # Table 6: 10 for CALVIN (20 for the real-world tasks)
    n_action_steps: int = 10  # OFT executes the whole chunk open loop

    # --- backbones (as `mvp`'s: hub names, local hub-shaped folders, or presets "dinov2_tiny", "llama_mini", ...) ---
    # OpenVLA's "dinosiglip-vit-so-224px": DINOv2 ViT-L/14 with registers + SigLIP so400m/14, 224 px.
    vision_backbones: tuple[str, ...] = ("facebook/dinov2-with-registers-large", "google/siglip-so400m-patch14-224")
    language_model: str = "meta-llama/Llama-2-7b-hf"
    tokenizer_name: str = "meta-llama/Llama-2-7b-hf"  # or "lerobot_vla_ext/byte-tokenizer" (offline)
    tokenizer_max_length: int = 48
    # OpenVLA's prompt ({task}: the instruction, lower-cased as OpenVLA does), ending in OFT's "▁" (above);
    # 0.2.0's "...\nOut:" ended at the colon, one token short of OpenVLA-7B's pretraining sequence.
    prompt_template: str = OPENVLA_PROMPT
    vision_feature_layer: int = -2  # Prismatic reads the second-to-last block's patch features
    projector: str = "fused_mlp"  # Prismatic's fused-GELU-MLP projector (mvp_encoders.VisualFeatures)
    vision_image_size: int | None = 224  # null = each backbone's own size
    # The hub backbones' transformers configs, saved with the checkpoint (as in `mvp`): loading builds from
    # them and takes every weight from the checkpoint, without the hub.
    backbone_configs: dict[str, dict[str, Any]] = field(default_factory=dict)
    # OFT's starting point: an OpenVLA checkpoint ("openvla/openvla-7b", or a folder laid out as it is; the paper
    # configs set it). Its two towers, trained projector and Llama-2 LM are read by name from its safetensors
    # (lerobot_vla_ext/backbones/openvla.py, no remote code) instead of the separate hub backbones and a fresh
    # projector; `vision_backbones` must then name OpenVLA's towers in its order and `language_model` its LM
    # (the defaults). null = start from the separate backbones named above.
    openvla_path: str | None = None

    # --- parallel decoding -----------------------------------------------------------------------------------
    # The sequence holds the perception tokens (patches of every camera, the prompt, the proprio token under
    # `sequence_layout="oft"`), then chunk x action_dim action slots (and EOS under "oft"); each action slot's
    # input embedding is zero ("empty"), its position its own. "bidirectional": every token attends to every
    # real token, as OFT's patched Llama does (its authors: "all attention masks become bidirectional",
    # openvla-oft issue 27); so the perception tokens see the action slots. "causal_prefix": the perception
    # tokens keep the LM's causal attention and only the tokens after them (the action slots, and the proprio
    # under "slots") attend to everything (the reading "bidirectional among the actions").
    attention_mode: str = "bidirectional"
    # Where the tokens sit and which hidden states the head reads (the paper does not say). "oft" (default, the
    # OFT code base): [BOS, patches, proprio, prompt, action slots, EOS], as OpenVLA inserts the patches after
    # BOS and OFT appends the proprio token to the patches and the stop token to the slots; the head reads the
    # hidden state at the position before each slot (OFT's slices `hidden[:, num_patches:-1]` against the labels
    # shifted by one). "slots": [patches, prompt, proprio, slots], the head reading the slots' own states.
    sequence_layout: str = "oft"
    use_proprio: bool = False  # Table 6: no for CALVIN, yes for the real-world tasks
    # The L1-regression head (OFT's MLPResNet): per chunk step, the action_dim slots' hidden states concatenated
    # -> LayerNorm, Linear(action_dim * d, h), ReLU, `action_head_blocks` residual blocks, LayerNorm, Linear(h,
    # action_dim). null = h = d, the LM width (4096 for Llama-2 7B, OFT's).
    action_head_hidden_dim: int | None = None
    action_head_blocks: int = 2

    # --- LoRA (Table 6: rank 32; OFT's code: alpha min(rank, 16), dropout 0, Gaussian init) ------------------------
    # Applied to every Linear of the vision towers and the LM; the proprio projector and the action head train in
    # full. 0 = full fine-tuning of everything.
    lora_rank: int = 32
    # Where LoRA goes besides: "backbones" (the towers and the LM; the projector trains in full: it is new when
    # the backbones come separately, not from `openvla_path`) or "all_linear" (the projector's linear layers
    # too, frozen under their adapters: OFT's `finetune.py`, PEFT's "all-linear" over the whole VLA, whose
    # projector OpenVLA-7B has trained). The paper configs start from OpenVLA-7B and use "all_linear".
    lora_targets: str = "backbones"

    # --- OFT's data recipe, where LeRobot's pipeline allows it --------------------------------------------------
    # True: a training sample whose chunk runs past its episode's end (any `action_is_pad` step) is left out of
    # the loss, as OFT's data pipeline drops such chunks (openvla-oft `prismatic/vla/datasets`); False: its real
    # steps count (LeRobot's padding, masked). The paper configs set True.
    drop_incomplete_chunks: bool = False
    # The side of the centre crop at inference, as a fraction of the image side (None: no crop). OFT trains with
    # a random resized crop of 90 % of the area (the paper configs pass it as LeRobot's
    # `--dataset.image_transforms`) and evaluates on the centre crop of that area, resized back (`center_crop`
    # in openvla-oft's eval scripts): sqrt(0.9) = 0.949 of the side.
    inference_center_crop: float | None = None
    # Action dimensions left in the data's units, not normalized (OFT's normalization mask, which leaves the gripper
    # out: [-1] for the last dimension; the model predicts them as they are). Empty: every dimension normalized.
    raw_action_dims: list[int] = field(default_factory=list)
    # True: action and state dimensions the dataset holds constant (q01 = q99) are set to 0 after normalization,
    # as OFT's (LeRobot's normalizer maps them to -1). Both as a processor step (OFTActionDimensionsStep).
    zero_constant_dims: bool = False
    lora_alpha: float | None = None  # null: min(rank, 16), OFT's
    lora_dropout: float = 0.0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.QUANTILES,  # OFT's "bounds_q99" for actions and proprio
            "ACTION": NormalizationMode.QUANTILES,
        }
    )
    # OFT's "bounds_q99" also clips the normalized actions and proprio to [-1, 1] (its code); LeRobot's QUANTILES
    # normalizer does not. true = clip (ClipNormalizedProcessorStep, after the normalizer); false = LeRobot's.
    clip_normalized: bool = True

    # --- optimization: Table 6's lr, OFT's AdamW (torch defaults) and MultiStepLR ------------------------------
    optimizer_lr: float = 5e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.01  # torch.optim.AdamW's default, which OFT keeps
    # OFT does not clip gradients; null = no clipping (LeRobot is given an infinite norm).
    optimizer_grad_clip_norm: float | None = None
    scheduler_decay_after: int = 100_000  # OFT's num_steps_before_decay: beyond Table 6's 50k CALVIN steps
    scheduler_decay_factor: float = 0.1

    def __post_init__(self):
        super().__post_init__()
        for name in ("chunk_size", "n_action_steps", "tokenizer_max_length", "action_head_blocks",
                     "scheduler_decay_after"):  # fmt: skip
            check_number(f"--policy.{name}", getattr(self, name), 1, integer=True)
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(f"`--policy.n_action_steps` ({self.n_action_steps}) cannot be greater than "
                              f"`--policy.chunk_size` ({self.chunk_size}).")  # fmt: skip
        if self.action_head_hidden_dim is not None:
            check_number("--policy.action_head_hidden_dim (or null)", self.action_head_hidden_dim, 1, integer=True)
        check_choice("--policy.attention_mode", self.attention_mode, ATTENTION_MODES)
        check_choice("--policy.sequence_layout", self.sequence_layout, SEQUENCE_LAYOUTS)
        check_choice("--policy.projector", self.projector, ("fused_mlp", "mlp"))
        check_choice("--policy.lora_targets", self.lora_targets, LORA_TARGETS)
        if self.inference_center_crop is not None:
            check_number("--policy.inference_center_crop (or null)", self.inference_center_crop, 0, 1, low_open=True)
        check_number("--policy.vision_feature_layer", self.vision_feature_layer, integer=True)
        if self.vision_image_size is not None:
            check_number("--policy.vision_image_size (px; null = each backbone's own)", self.vision_image_size, 1,
                         integer=True)  # fmt: skip
        check_number("--policy.lora_rank (0 = full fine-tuning)", self.lora_rank, 0, integer=True)
        if self.lora_alpha is not None:
            check_number("--policy.lora_alpha (or null)", self.lora_alpha, 0, low_open=True)
        check_number("--policy.lora_dropout", self.lora_dropout, 0, 1, high_open=True)
        if "{task}" not in self.prompt_template:
            raise ConfigError(f"`--policy.prompt_template` must contain '{{task}}'. Got {self.prompt_template!r}.")
        check_number("--policy.optimizer_lr", self.optimizer_lr, 0, low_open=True)
        check_number("--policy.optimizer_weight_decay", self.optimizer_weight_decay, 0)
        if self.optimizer_grad_clip_norm is not None:
            check_number("--policy.optimizer_grad_clip_norm (or null)", self.optimizer_grad_clip_norm, 0,
                         low_open=True)  # fmt: skip
        check_number("--policy.scheduler_decay_factor", self.scheduler_decay_factor, 0, 1, low_open=True)
        if not self.vision_backbones:
            raise ConfigError("`--policy.vision_backbones` needs at least one name, e.g. '[dinov2_tiny]'.")
        from lerobot_vla_ext.backbones.mvp_encoders import check_backbone_names

        check_backbone_names(self.vision_backbones, self.language_model)
        if self.openvla_path is not None:
            from lerobot_vla_ext.backbones.openvla import OPENVLA_VISION_BACKBONES

            if tuple(self.vision_backbones) != OPENVLA_VISION_BACKBONES or "/" not in self.language_model:
                raise ConfigError(
                    f"`--policy.openvla_path` {self.openvla_path} needs `--policy.vision_backbones` "
                    f"{list(OPENVLA_VISION_BACKBONES)} (OpenVLA's towers, in its order) and a hub-named "
                    f"`--policy.language_model`; got {list(self.vision_backbones)} and {self.language_model!r}."
                )
            check_choice("--policy.projector (with --policy.openvla_path)", self.projector, ("fused_mlp",))

    def validate_features(self) -> None:
        if not self.image_features:
            raise ConfigError(f"`{self.type}` needs at least one image feature (observation.images.*).")
        if self.action_feature is None:
            raise ConfigError(f"`{self.type}` needs an `action` output feature.")
        if self.use_proprio and self.robot_state_feature is None:
            raise ConfigError(f"`--policy.use_proprio=true` needs an `observation.state` input feature; the "
                              f"dataset has {sorted(self.input_features)}.")  # fmt: skip
        dims = self.action_feature.shape[0]
        for dim in self.raw_action_dims:
            check_number(f"--policy.raw_action_dims ({dims}-D actions)", dim, -dims, dims - 1, integer=True)

    @property
    def lora_scale_alpha(self) -> float:
        return self.lora_alpha if self.lora_alpha is not None else min(self.lora_rank, 16)

    def get_optimizer_preset(self) -> AdamWConfig:
        clip = float("inf") if self.optimizer_grad_clip_norm is None else self.optimizer_grad_clip_norm
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=clip)  # fmt: skip

    def get_scheduler_preset(self) -> StepDecaySchedulerConfig:
        return StepDecaySchedulerConfig(
            num_warmup_steps=0, decay_after=self.scheduler_decay_after, factor=self.scheduler_decay_factor
        )  # OFT has no warmup

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def language_model_depth(self) -> int:
        """The LM's number of blocks: from the preset or the saved config, else its hub / local config."""
        from lerobot_vla_ext.backbones.mvp_encoders import language_model_config

        saved = self.backbone_configs.get(self.language_model)
        return language_model_config(self.language_model, saved).num_hidden_layers
