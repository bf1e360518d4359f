"""`mvp`: MVP's model (vision -> memory -> causal LM -> cognition feature -> DiT head) and LeRobot policy.

Batch contract in training (LeRobot delta indices, K = history_length):
    "observation.images.<cam>": (B, K + 1, 3, H, W) frames t - sK .. t - s, t   ((B, 3, H, W) when K = 0)
    "observation.images.<cam>_is_pad": (B, K + 1)                               True before the episode start
    "action": (B, K + N, A) past actions a_{t-sK} .. a_{t-s}, then the chunk a_t .. a_{t+N-1} (normalized)
    "action_is_pad": (B, K + N)
    "observation.language.tokens" / "...attention_mask": (B, L)
At inference the batch holds the current frame only; past frames and executed actions come from the
policy's `HistoryBuffer`, so each step encodes one new frame.
"""


import logging
from collections import deque
from typing import ClassVar

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn

from lerobot_vla_ext.adapters import PeftDefaults, backbone_adapter_targets, fully_trained_towers
from lerobot_vla_ext.backbones.mvp_encoders import (
    adaptive_pool_grid,
    build_backbones,
    eager_attention,
)
from lerobot_vla_ext.build_notes import after_build, before_build
from lerobot_vla_ext.cards import CardMixin
from lerobot_vla_ext.checkpoints import checkpoint_config, keep_saved_backbone_configs, reading_checkpoint
from lerobot_vla_ext.checks import ConfigError, check_finite_loss, check_training_dataset
from lerobot_vla_ext.methods.action_layout import covering_affine
from lerobot_vla_ext.methods.dit import DiTActionHead
from lerobot_vla_ext.methods.memory import HistoryBuffer, interleave, shorter_history
from lerobot_vla_ext.observations import check_inference_batch
from lerobot_vla_ext.sharding import declare_wrap_units, repeated_blocks

from .configuration_mvp import MVPConfig

logger = logging.getLogger(__name__)


class CognitionToken(nn.Module):
    """The learned token appended after the current frame (eq. 9) whose last hidden state is f_t. A module of its
    own so that a PEFT adapter trains and saves it (`modules_to_save`); 0.2.0 saved it as `model.cognition`."""

    def __init__(self, width: int):
        super().__init__()
        self.embedding = nn.Parameter(torch.randn(width) * 0.02)  # (D,)

    def forward(self) -> Tensor:
        return self.embedding


def _read_earlier_names(module, state_dict, prefix, *args) -> None:
    """MVPModel's load-state-dict pre-hook: the cognition token saved as MVPModel's parameter (0.2.0) loads into
    `CognitionToken.embedding`."""
    if f"{prefix}cognition" in state_dict:
        state_dict[f"{prefix}cognition.embedding"] = state_dict.pop(f"{prefix}cognition")


class MVPModel(nn.Module):
    def __init__(self, config: MVPConfig):
        super().__init__()
        self.config = config
        self.language_model, self.visual = build_backbones(config)  # eq. 6's f_o and the LM
        width = self.language_model.config.hidden_size
        action_dim = config.action_feature.shape[0]
        self.action_embed = nn.Sequential(nn.Linear(action_dim, width), nn.GELU(), nn.Linear(width, width))  # eq. 7
        self.cognition = CognitionToken(width)
        self.register_load_state_dict_pre_hook(_read_earlier_names)  # 0.2.0's `model.cognition`
        self.head = DiTActionHead(
            action_dim,
            config.chunk_size,
            width,
            width=config.dit_width,
            depth=config.dit_depth,
            num_heads=config.dit_heads,
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            num_inference_steps=config.num_inference_steps,
            cfg_scale=config.cfg_scale,
            cond_dropout=config.cond_dropout,
            repeated_diffusion_steps=config.repeated_diffusion_steps,
            condition=config.dit_condition,
        )
        # Actions normalized with the dataset's stats -> with the rotation-covering range (`set_action_stats`);
        # identity until set. Saved, so inference maps back exactly as training mapped in.
        self.register_buffer("covering_scale", torch.ones(action_dim))
        self.register_buffer("covering_shift", torch.zeros(action_dim))

    def set_action_stats(self, action_stats: dict) -> None:
        """The covering map for the dataset stats the normalizer uses (`covering_affine`)."""
        config = self.config
        scale, shift = covering_affine(action_stats, config.action_layout, config.so3_mode,
                                       config.normalization_mapping["ACTION"])  # fmt: skip
        self.covering_scale.copy_(scale)
        self.covering_shift.copy_(shift)

    def to_covering(self, actions: Tensor) -> Tensor:
        """Normalized actions (B, T, A) -> the range every rotation of the SO(3) step stays inside."""
        return actions * self.covering_scale + self.covering_shift

    def from_covering(self, actions: Tensor) -> Tensor:
        return (actions - self.covering_shift) / self.covering_scale

    def encode_frames(self, images: list[Tensor]) -> tuple[Tensor, Tensor]:
        """Per-camera images (B', 3, H, W) -> full tokens (B', T, D) and pooled tokens (B', P, D), cameras
        concatenated along the tokens."""
        if len({camera.shape for camera in images}) == 1:  # one pass of the towers for all cameras
            grids = self.visual(torch.cat(images)).chunk(len(images))  # (B', h, w, D) each
        else:
            grids = [self.visual(camera) for camera in images]
        full = [grid.flatten(1, 2) for grid in grids]
        pooled = [adaptive_pool_grid(grid, tuple(self.config.pool_size)).flatten(1, 2) for grid in grids]
        return torch.cat(full, dim=1), torch.cat(pooled, dim=1)

    def cognition_feature(self, tokens, token_mask, past_frames, past_actions, history_mask, current,
                          output_attentions: bool = False):  # fmt: skip
        """f_t (B, D) of eq. 9, plus (attentions, segments, mask) when `output_attentions`."""
        language = self.language_model.get_input_embeddings()(tokens)
        embeddings, mask, segments = interleave(
            language, token_mask, past_frames, self.action_embed(past_actions), history_mask, current, self.cognition()
        )
        with eager_attention(self.language_model, enabled=output_attentions):
            out = self.language_model(inputs_embeds=embeddings, attention_mask=mask.long(), use_cache=False,
                                      output_attentions=output_attentions)  # fmt: skip
        feature = out.last_hidden_state[:, -1]  # the cognition token's last hidden state
        return feature, ((out.attentions, segments, mask) if output_attentions else None)


def _action_stats(dataset_stats, dataset_meta) -> dict | None:
    """The training dataset's action stats (make_policy passes them with the metadata), None at evaluation."""
    stats = dataset_stats if dataset_stats is not None else getattr(dataset_meta, "stats", None)
    return stats.get(ACTION) if stats else None


class MVPPolicy(PeftDefaults, CardMixin, PreTrainedPolicy):
    config_class = MVPConfig
    name = "mvp"
    # FSDP2 wrap units (`--parallelism.dp_shard`): resolved from the built model in __init__ (the vision towers'
    # and the LM's repeated blocks, whatever backbones the config names, and the DiT's blocks), see
    # lerobot_vla_ext/sharding.py. `--accelerator.fsdp.wrap_modules` still overrides them.
    DIT_BLOCK = "TransformerEncoderLayer"  # lerobot_vla_ext.methods.dit: torch's encoder layers
    # The action queue `select_action` serves from, for LeRobot's drop_queued_actions / count_queued_actions; the
    # memory of past frames and actions is not a queue of planned actions and is kept (as 0.7.1 asks).
    _action_queue_attrs: ClassVar[tuple[str, ...]] = ("_queue",)

    def __init__(self, config: MVPConfig, dataset_meta=None, dataset_stats=None, **kwargs):
        super().__init__(config)
        self.tag_for_the_hub(config)
        before_build(config)
        check_training_dataset(config, dataset_meta)
        config.validate_features()
        if dataset_meta is not None:  # lerobot-train's make_policy passes the training dataset's metadata
            longest = max(int(n) for n in dataset_meta.episodes["length"])
            reach = config.history_length * config.history_stride
            if reach >= longest:
                logger.warning(
                    "MVP: --policy.history_length x --policy.history_stride = %d reaches past the longest episode "
                    "(%d frames): no training sample has a full history; the padded steps are masked out.",
                    reach, longest,
                )  # fmt: skip
        self.config = config
        self.model = MVPModel(config)
        declare_wrap_units(self, [*repeated_blocks(self.model), self.DIT_BLOCK])
        self._dataset_action_stats = _action_stats(dataset_stats, dataset_meta)
        if self._dataset_action_stats is not None:
            self.model.set_action_stats(self._dataset_action_stats)
        self.to(config.device)
        self.reset()
        after_build(config, self)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """PreTrainedPolicy's loading; a user's config takes the checkpoint's backbone configs. (The processors of
        a checkpoint with others than ours are rebuilt by `make_mvp_pre_post_processors_from_pretrained`.)"""
        with reading_checkpoint(pretrained_name_or_path):
            saved = (checkpoint_config(pretrained_name_or_path, kwargs.get("revision")) or {}).get("type")
            if saved not in (None, cls.name):  # no tensor of another type's checkpoint is MVP's: it would load none
                raise ConfigError(
                    f"--policy.pretrained_path={pretrained_name_or_path} is a `{saved}` checkpoint, and `mvp` shares "
                    "no weights with it (it would train from random weights); start from an `mvp` checkpoint, or "
                    "leave --policy.pretrained_path out and name the backbones (--policy.vision_backbones, "
                    "--policy.language_model)."
                )
            if config is not None:
                keep_saved_backbone_configs(config, pretrained_name_or_path, kwargs.get("revision"))
            policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        if policy._dataset_action_stats is not None:  # training: the dataset's stats, as the normalizer's
            policy.model.set_action_stats(policy._dataset_action_stats)
        return policy

    def get_optim_params(self):
        return self.parameters()

    def adapter_targets(self) -> str:
        """`--peft` adapters on every linear layer of the LM and of the pretrained towers (as OFT's LoRA)."""
        return backbone_adapter_targets(self)

    def trained_in_full(self) -> list[str]:
        """Under `--peft`, what MVP adds to its VLM trains in full: the projector (eq. 6), the memory's action
        embedding (eq. 7), the cognition token (eq. 9) and the DiT head (eq. 11); a CNN tower too (not pretrained)."""
        return ["model.visual.mlp", "model.action_embed", "model.cognition", "model.head", *fully_trained_towers(self)]

    def chunk_inference_spec(self):
        """Refused with a memory (LeRobot's chunk server and RTC call `predict_action_chunk` alone): the memory of
        past pooled frames and executed actions advances in `select_action`, one control step at a time."""
        if self.config.history_length:
            raise ValueError(
                f"`mvp` with --policy.history_length={self.config.history_length} cannot be served in chunks: its "
                "memory of past frames and executed actions advances in `select_action`, one control step at a "
                "time; run it with lerobot-eval or `lerobot-rollout --inference.type=sync`."
            )
        return super().chunk_inference_spec()

    def reset(self):
        """Clears the action queue and the memory (called by lerobot-eval at each rollout's start)."""
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self.memory = HistoryBuffer(self.config.history_length, self.config.history_stride)

    # --- training -------------------------------------------------------------------------------------------
    def _training_inputs(self, batch: dict[str, Tensor]):
        config, history = self.config, self.config.history_length
        cameras = config.image_keys
        first = batch[cameras[0]]
        if history and first.ndim != 5:
            raise ValueError(
                f"`{cameras[0]}` must hold K + 1 = {history + 1} frames (B, K + 1, 3, H, W) for history_length "
                f"{history}; got {tuple(first.shape)}. Train with the policy's delta indices (lerobot-train does)."
            )
        batch_size = first.shape[0]
        frames = [batch[key].reshape(-1, *batch[key].shape[-3:]) for key in cameras]  # (B (K+1), 3, H, W)
        full, pooled = self.model.encode_frames(frames)
        steps = history + 1
        current = full.view(batch_size, steps, *full.shape[1:])[:, -1]
        past_frames = pooled.view(batch_size, steps, *pooled.shape[1:])[:, :history]
        actions = self.model.to_covering(batch[ACTION])
        action_pad = batch.get(f"{ACTION}_is_pad")
        if action_pad is None:
            action_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
        pad = batch.get(f"{cameras[0]}_is_pad")
        history_mask = ~action_pad[:, :history].bool()
        if pad is not None and history:
            history_mask &= ~pad[:, :history].bool()
        if self.training:
            history_mask = shorter_history(history_mask, config.shorter_history_prob)
        return current, past_frames, actions[:, :history], history_mask, actions[:, history:], ~action_pad[:, history:]

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Eq. 11 on the chunk, conditioned on f_t of the history-augmented sequence (eq. 9)."""
        current, past_frames, past_actions, history_mask, chunk, chunk_mask = self._training_inputs(batch)
        feature, _ = self.model.cognition_feature(
            batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], past_frames, past_actions, history_mask,
            current,
        )  # fmt: skip
        per_sample = self.model.head.loss(chunk, feature, chunk_mask)
        output = {"history_steps": float(history_mask.float().sum(-1).mean()) if history_mask.numel() else 0.0}
        if reduction == "none":
            output["loss"] = per_sample.mean().item()
            check_finite_loss(self, output)
            return per_sample, output
        loss = per_sample.mean()
        output["loss"] = loss.item()
        check_finite_loss(self, output)
        return loss, output

    # --- inference ------------------------------------------------------------------------------------------
    def _current(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        return self.model.encode_frames([batch[key] for key in self.config.image_keys])

    def memory_feature(self, batch: dict[str, Tensor], current: Tensor, pooled: Tensor, **kwargs):
        """f_t from the current frame's tokens and the memory (past pooled frames, executed actions)."""
        action_dim = self.config.action_feature.shape[0]
        frames, actions, mask = self.memory.history(
            current.shape[0], tuple(pooled.shape[1:]), action_dim, current.device, current.dtype
        )
        return self.model.cognition_feature(
            batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], frames, self.model.to_covering(actions),
            mask, current, **kwargs,
        )  # fmt: skip

    def training_feature(self, batch: dict[str, Tensor], **kwargs):
        """f_t of a training-format batch (history from delta indices), as `forward` computes it."""
        current, past_frames, past_actions, history_mask, _, _ = self._training_inputs(batch)
        return self.model.cognition_feature(
            batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], past_frames, past_actions, history_mask,
            current, **kwargs,
        )  # fmt: skip

    def _chunk(self, batch: dict[str, Tensor], current: Tensor, pooled: Tensor, noise: Tensor | None = None):
        feature, _ = self.memory_feature(batch, current, pooled)
        return self.model.from_covering(self.model.head.sample(feature, noise=noise))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """The chunk (B, N, A) for the current frame and the memory so far (the memory is not advanced)."""
        check_inference_batch(batch, self.config.input_features, self.config.type)
        self.eval()
        current, pooled = self._current(batch)
        return self._chunk(batch, current, pooled, noise)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """One action (B, A); encodes the new frame, re-plans when the queue is empty, then remembers the
        pooled frame and the action it returns (the one the env executes)."""
        check_inference_batch(batch, self.config.input_features, self.config.type)
        self.eval()
        current, pooled = self._current(batch)
        if not self._queue:
            chunk = self._chunk(batch, current, pooled, noise)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        action = self._queue.popleft()
        self.memory.push(pooled, action)
        return action
