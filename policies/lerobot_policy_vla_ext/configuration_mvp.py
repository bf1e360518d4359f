"""`mvp`: the memory-based VLA of paper 003_33b091b8aeb1cc26 (CogACT-style, with episodic memory).

Defaults are the paper's (Sec. 3.3, Table 7 pretraining column) and CogACT's (DiT-B head, DDIM 10 steps,
CFG 1.5, 8 repeated diffusion steps, chunk 16, q01/q99 action normalization): DINOv2 + SigLIP vision, a
Llama-2-7B LM, memory 8 with (4, 4) pooling. Tiny presets for tests and a small CPU preset are in
configs/ and `lerobot_vla_ext.backbones.mvp_encoders`.
"""

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS
from lerobot_vla_ext.methods.memory import history_indices
from lerobot_vla_ext.methods.so3 import AXIS_MODES


@PreTrainedConfig.register_subclass("mvp")
@dataclass
class MVPConfig(PreTrainedConfig):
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

    # --- memory (eqs. 7-9, appendix A.3, Table 7) ----------------------------------------------------------
    history_length: int = 8  # K past frames and actions (0 = Markovian)
    # s: the past frames / actions are those at t - sK, ..., t - s (1 = every step, the paper).
    history_stride: int = 1
    pool_size: tuple[int, int] = (4, 4)  # adaptive pooling of past frames: (4, 4) pretraining, (2, 2) fine-tuning
    shorter_history_prob: float = 0.2  # train on a history of length U{1..K-1} with this probability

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
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"`n_action_steps` ({self.n_action_steps}) cannot be greater than `chunk_size` ({self.chunk_size})."
            )
        for name in ("history_length", "history_stride"):
            if getattr(self, name) < (0 if name == "history_length" else 1):
                raise ValueError(
                    f"`{name}` must be >= {0 if name == 'history_length' else 1}. Got {getattr(self, name)}."
                )
        if len(self.pool_size) != 2 or min(self.pool_size) < 1:
            raise ValueError(f"`pool_size` must be two positive ints. Got {self.pool_size}.")
        if not 0 <= self.shorter_history_prob <= 1:
            raise ValueError(f"`shorter_history_prob` must be in [0, 1]. Got {self.shorter_history_prob}.")
        if self.so3_mode not in AXIS_MODES:
            raise ValueError(f"`so3_mode` must be one of {AXIS_MODES}. Got {self.so3_mode!r}.")
        if self.action_layout not in ACTION_LAYOUTS:
            raise ValueError(f"`action_layout` must be one of {sorted(ACTION_LAYOUTS)}. Got {self.action_layout!r}.")
        if self.cfg_scale < 1:
            raise ValueError(f"`cfg_scale` must be >= 1 (1 = no guidance). Got {self.cfg_scale}.")

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("MVP needs at least one image feature (observation.images.*).")
        if self.action_feature is None:
            raise ValueError("MVP needs an `action` output feature.")
        dim = self.action_feature.shape[0]
        if self.so3_mode != "off" and ACTION_LAYOUTS[self.action_layout].dim != dim:
            raise ValueError(
                f"`action_layout` {self.action_layout!r} is {ACTION_LAYOUTS[self.action_layout].dim}-D but the "
                f"action feature is {dim}-D: choose the matching layout or `so3_mode=off`."
            )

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
