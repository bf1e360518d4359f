"""`mvp`: the memory-based VLA of the MVP paper (OpenReview Yz2DnYBJXd; CogACT-style, with episodic memory).

Defaults are the paper's (Sec. 3.3, Table 7 pretraining column) and CogACT's (DiT-B head, DDIM 10 steps,
CFG 1.5, 8 repeated diffusion steps, chunk 16, q01/q99 action normalization): DINOv2 + SigLIP vision, a
Llama-2-7B LM, memory 8 with (4, 4) pooling. Tiny presets for tests and a small CPU preset are in
configs/ and `lerobot_vla_ext.backbones.mvp_encoders`.
"""

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS, check_layout_names
from lerobot_vla_ext.methods.memory import history_indices
from lerobot_vla_ext.methods.so3 import AXIS_MODES

MAX_HISTORY = 1024  # --policy.history_length bound (a 100,000-step history once grew to 20 GB)


@PreTrainedConfig.register_subclass("mvp")
@dataclass
class MVPConfig(PreTrainedConfig):
    # What the saved processors depend on (see VLAExtPI0Config.processor_fields).
    processor_fields: ClassVar[tuple[str, ...]] = (
        "tokenizer_name", "tokenizer_max_length", "so3_mode", "so3_max_angle_deg", "action_layout", "so3_seed",
    )  # fmt: skip

    n_obs_steps: int = 1
    chunk_size: int = 16  # N, CogACT's action chunk
    n_action_steps: int = 16

    # --- backbones (hub names, or presets of lerobot_vla_ext.backbones.mvp_encoders: "cnn", "dinov2_tiny", ...) ------
    # Eq. 6: the encoders' patch tokens are concatenated per patch and projected by an MLP to the LM width.
    # CogACT's are DINOv2 ViT-L/14 (with registers) + SigLIP so400m/14 at 224 px.
    vision_backbones: tuple[str, ...] = ("facebook/dinov2-with-registers-large", "google/siglip-so400m-patch14-224")
    language_model: str = "meta-llama/Llama-2-7b-hf"  # CogACT's LLM; presets "llama_tiny", "llama_small"
    tokenizer_name: str = "meta-llama/Llama-2-7b-hf"  # or "lerobot_vla_ext/byte-tokenizer" (offline)
    tokenizer_max_length: int = 32
    # The patch features fed to the projector: -2 = the penultimate block's output (CogACT / Prismatic read
    # the second-to-last layer), -1 = the model's last_hidden_state (after its final norm).
    vision_feature_layer: int = -2
    # f_o's projector: "fused_mlp" = CogACT's 3-layer MLP over the fused patch features (4x hidden), "mlp" = a
    # 2-layer MLP (this project's earlier reading of eq. 6's "MLP").
    projector: str = "fused_mlp"
    # The images every vision backbone sees (square, px): CogACT's 224 (a 16 x 16 grid at patch 14; the DINOv2
    # hub config's own 518 would give 37 x 37). null = each backbone's own size (its config's, or the preset's).
    vision_image_size: int | None = 224
    # The transformers configs of the hub backbones (name -> config dict), filled when the model is first
    # built from the hub and saved with the checkpoint, so that loading a checkpoint builds the backbones from
    # these alone and takes every weight from the checkpoint: no hub access, no 7B download overwritten.
    backbone_configs: dict[str, dict[str, Any]] = field(default_factory=dict)

    # --- memory (eqs. 7-9, appendix A.3, Table 7) ----------------------------------------------------------
    history_length: int = 8  # K past frames and actions (0 = Markovian)
    # s: the past frames / actions are those at t - sK, ..., t - s (1 = every step, the paper).
    history_stride: int = 1
    pool_size: tuple[int, int] = (4, 4)  # adaptive pooling of past frames: (4, 4) pretraining, (2, 2) fine-tuning
    # Appendix A.3, pretraining: "a shorter history length, randomly selected between 1 and 7, is employed with
    # probability 0.2" (history U{1..K-1}). A pretraining device: configs/mvp_finetune_paper.json sets 0.
    shorter_history_prob: float = 0.2

    # --- DiT head and diffusion (CogACT) -------------------------------------------------------------------
    dit_width: int = 768
    dit_depth: int = 12
    dit_heads: int = 12
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10  # DDIM
    cfg_scale: float = 1.5  # classifier-free guidance (1.0 = off)
    cond_dropout: float = 0.1  # f_t replaced by the learned unconditional token in training
    repeated_diffusion_steps: int = 8
    # The DiT's condition: "sum" = one token, the timestep embedding plus f_t (CogACT's), "tokens" = two tokens
    # [timestep embedding, f_t] (this project's earlier reading).
    dit_condition: str = "sum"

    # --- feedback learning (Sec. 3.2, eq. 5; Table 5) ------------------------------------------------------
    # One rotation R per training sample applied to all its past and future actions (before normalization),
    # never at inference. "z" +-45 deg is the paper's best; "xyz", "uniform" and "off" for the ablation.
    so3_mode: str = "z"
    so3_max_angle_deg: float = 45.0
    # Layout of the action vector for the rotation: CogACT's 7-D [xyz, roll-pitch-yaw, gripper] by default;
    # "xyz_gripper" for MetaWorld's 4-D actions, "xyz_rotvec_gripper" for LIBERO's.
    action_layout: str = "xyz_rpy_gripper"
    so3_seed: int = 0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,  # MVP / CogACT use no proprioception
            "ACTION": NormalizationMode.QUANTILES,  # q01 / q99 -> [-1, 1]
        }
    )

    # --- optimization (Table 7): AdamW, lr 2e-5 constant, no warmup, weight decay 0, clip 1 -----------------
    optimizer_lr: float = 2e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        for name, low in [("chunk_size", 1), ("n_action_steps", 1), ("history_stride", 1), ("tokenizer_max_length", 1),
                          ("dit_width", 1), ("dit_depth", 1), ("dit_heads", 1), ("num_train_timesteps", 1),
                          ("num_inference_steps", 1), ("repeated_diffusion_steps", 1)]:  # fmt: skip
            check_number(f"--policy.{name}", getattr(self, name), low, integer=True)
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(
                f"`--policy.n_action_steps` ({self.n_action_steps}) cannot be greater than `--policy.chunk_size` "
                f"({self.chunk_size})."
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ConfigError(
                f"`--policy.num_inference_steps` ({self.num_inference_steps}) cannot exceed "
                f"`--policy.num_train_timesteps` ({self.num_train_timesteps}): DDIM picks its steps among them."
            )
        # K: the paper's largest is 128 (its latency study); each extra step adds pooled tokens to every sample.
        check_number("--policy.history_length", self.history_length, 0, MAX_HISTORY, integer=True)
        if len(self.pool_size) != 2:
            raise ConfigError(f"`--policy.pool_size` must be two positive ints [h, w]. Got {self.pool_size}.")
        for size in self.pool_size:
            check_number("--policy.pool_size", size, 1, integer=True)
        check_number("--policy.shorter_history_prob", self.shorter_history_prob, 0, 1)
        check_number("--policy.cond_dropout", self.cond_dropout, 0, 1, high_open=True)
        check_number("--policy.cfg_scale (1 = no guidance)", self.cfg_scale, 1)
        check_choice("--policy.so3_mode", self.so3_mode, AXIS_MODES)
        check_choice("--policy.projector", self.projector, ("fused_mlp", "mlp"))
        if self.vision_image_size is not None:
            check_number("--policy.vision_image_size (px; null = each backbone's own)", self.vision_image_size, 1,
                         integer=True)  # fmt: skip
        check_choice("--policy.dit_condition", self.dit_condition, ("sum", "tokens"))
        check_number("--policy.vision_feature_layer", self.vision_feature_layer, integer=True)
        check_number("--policy.so3_max_angle_deg", self.so3_max_angle_deg, 0, 180)
        check_choice("--policy.action_layout", self.action_layout, ACTION_LAYOUTS)
        check_number("--policy.optimizer_lr", self.optimizer_lr, 0, low_open=True)
        check_number("--policy.optimizer_weight_decay", self.optimizer_weight_decay, 0)
        check_number("--policy.optimizer_grad_clip_norm", self.optimizer_grad_clip_norm, 0, low_open=True)
        if not self.vision_backbones:
            raise ConfigError("`--policy.vision_backbones` needs at least one name, e.g. '[cnn_tiny]'.")
        from lerobot_vla_ext.backbones.mvp_encoders import check_backbone_names

        check_backbone_names(self.vision_backbones, self.language_model)

    def validate_features(self) -> None:
        if not self.image_features:
            raise ConfigError("MVP needs at least one image feature (observation.images.*).")
        if self.action_feature is None:
            raise ConfigError("MVP needs an `action` output feature.")
        dim = self.action_feature.shape[0]
        if self.so3_mode != "off" and ACTION_LAYOUTS[self.action_layout].dim != dim:
            raise ConfigError(
                f"`--policy.action_layout` {self.action_layout!r} is {ACTION_LAYOUTS[self.action_layout].dim}-D but "
                f"the action feature is {dim}-D: choose the matching layout or `--policy.so3_mode=off`."
            )

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's make_policy with the training dataset's features: the SO(3) layout must mean what
        the dataset's action names say (right size, wrong meaning is refused too)."""
        names = features.get("action", {}).get("names")
        if self.so3_mode != "off" and names:
            check_layout_names(ACTION_LAYOUTS[self.action_layout], names, "--policy.action_layout")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None  # constant learning rate (Table 7)

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """Frames t - sK, ..., t - s, t (None for K = 0: the current frame only)."""
        return [*history_indices(self.history_length, self.history_stride), 0] if self.history_length else None

    @property
    def action_delta_indices(self) -> list[int]:
        """The K past actions (same offsets as the past frames), then the chunk a_t .. a_{t+N-1}."""
        return [*history_indices(self.history_length, self.history_stride), *range(self.chunk_size)]

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def image_keys(self) -> list[str]:
        return [key for key, feature in self.input_features.items() if feature.type is FeatureType.VISUAL]
