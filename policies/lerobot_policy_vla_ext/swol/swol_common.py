"""What every SWOL-augmented type shares: its config fields, the training loss and the processor steps.

A SWOL type is its base (`vla_ext_pi0`, `vla_ext_pi05`, `vla_ext_pi0fast`: LeRobot's PI0 / PI05 / PI0Fast at
any size; `vla_ext_oft`) plus `SWOLConfigFields` in the config and `SWOLPolicy` before the base policy in the
bases. Only `forward` (training) changes; `select_action` / `predict_action_chunk` are the base's, and the
predictor is never called there. Hooks adapt it to a base: `_base_forward` (the base's loss), `_perception_pass`
(the perception tokens' embeddings and attention) or the whole `_auxiliary_pass` (OFT); pi0-FAST's single causal
sequence [images, language, action tokens] has its perception tokens first, and they attend only among themselves,
so their stream in the training pass is the prefix-only pass's. OFT's perception tokens attend to its (empty)
action slots too, so its auxiliary pass is the whole parallel-decoding sequence at t + c, cut to the perception
tokens.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import ClassVar

import torch
from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor

from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.checks import ConfigError, check_choice, check_finite_loss, check_number
from lerobot_vla_ext.methods.swol import (
    DWM_TARGETS,
    MODES,
    PREDICTORS,
    TOKEN_SETS,
    Predictor,
    capture_stream,
    future_is_pad,
    resolve_layers,
    split_future,
    swol_loss,
)
from lerobot_vla_ext.transforms.swol import SWOLFuturePromptStep, SWOLSplitFutureStep

logger = logging.getLogger(__name__)


@dataclass
class SWOLConfigFields:
    """SWOL's hyperparameters (paper defaults: Tables 3, 8-11; module docstring of lerobot_vla_ext.methods.swol)."""

    # "swol" | "dwm" (input: layer 1) | "dwmd" (input and target: layer L), Table 11.
    swol_mode: str = "swol"
    # DWM's target layer. The paper fixes only DWM's input ("the first-layer representation as input"), so
    # "swol" (default, the literal reading) keeps SWOL's `swol_target_layer`; "input" also puts the target at
    # layer 1 (world modeling entirely in the first layer).
    swol_dwm_target: str = "swol"
    swol_weight: float = 1e-4  # w of L_base + w * L_SWOL (Table 10)
    # Layers (lerobot_vla_ext.backbones.vlm_layers convention: l = output of block l, 0 = embeddings, negative counts
    # from L + 1, so -1 = L, the last block's output). Used by mode "swol"; "dwm" fixes the input, "dwmd" both.
    swol_input_layer: int = -1  # Z^L_P, current observation
    swol_target_layer: int = 9  # Z^l_P', observation at t + c ("layer 9" of pi0's 18, Table 8)
    swol_predictor: str = "mlp"  # mlp (one hidden layer, width d) | linear | transformer (Table 9)
    swol_predictor_hidden_dim: int | None = None  # None: d, the VLM width (appendix C.3)
    swol_predictor_heads: int = 8  # transformer predictor only
    # c: how far ahead the target frame is. None: the chunk length (`chunk_size`), as in the paper.
    swol_future_offset: int | None = None
    # Perception tokens in the loss: "all" (image and language tokens, the paper) | "image". Tokens are compared
    # position by position; with state in the prompt (pi0.5) the prompt lengths of t and t + c can differ.
    swol_tokens: str = "all"

    def validate_swol(self) -> None:
        for name, valid in [("swol_mode", MODES), ("swol_predictor", PREDICTORS), ("swol_tokens", TOKEN_SETS),
                            ("swol_dwm_target", DWM_TARGETS)]:  # fmt: skip
            check_choice(f"--policy.{name}", getattr(self, name), valid)
        check_number("--policy.swol_weight", self.swol_weight, 0)
        depth = self.swol_vlm_depth  # None: known once the model is built (SWOLPolicy checks again then)
        for name in ("swol_input_layer", "swol_target_layer"):
            low, high = (None, None) if depth is None else (-(depth + 1), depth)
            layers = "" if depth is None else f", {depth} layers"
            check_number(f"--policy.{name} (for {self.swol_vlm_name!r}{layers})", getattr(self, name), low, high,
                         integer=True)  # fmt: skip
        for name in ("swol_future_offset", "swol_predictor_hidden_dim"):
            if getattr(self, name) is not None:
                check_number(f"--policy.{name} (or null)", getattr(self, name), 1, integer=True)
        check_number("--policy.swol_predictor_heads", self.swol_predictor_heads, 1, integer=True)
        if getattr(self, "use_relative_actions", False):
            raise ConfigError(
                "`--policy.use_relative_actions=true` is not supported with SWOL (two-frame observations)."
            )

    @property
    def swol_vlm_name(self) -> str:
        return self.vlm_size

    @property
    def swol_vlm_depth(self) -> int | None:
        """L, the VLM's number of blocks (the pi family's PaliGemma; `swol_oft` overrides it)."""
        return self.vlm_gemma.depth

    @property
    def swol_layers(self) -> tuple[int, int]:
        """(input layer, target layer) as indices in 0..L."""
        depth = self.swol_vlm_depth
        layers = (self.swol_input_layer, self.swol_target_layer)
        return resolve_layers(self.swol_mode, *layers, depth, self.swol_dwm_target)

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """Frames t and t + c of every observation key (LeRobot adds `<key>_is_pad`); the base's (the current
        frame) inside `current_frame_only()`."""
        if self.__dict__.get("_current_frame_only"):
            return super().observation_delta_indices
        return [0, self.chunk_size if self.swol_future_offset is None else self.swol_future_offset]

    @contextmanager
    def current_frame_only(self) -> Iterator[None]:
        """Inside, the config samples what the base samples: t + c is a training target, never an input."""
        self.__dict__["_current_frame_only"] = True
        try:
            yield
        finally:
            del self.__dict__["_current_frame_only"]


class SWOLPolicy:
    """Mixin before a `vla_ext_pi0` / `vla_ext_pi05` policy: adds P_pred and the SWOL term to `forward`."""

    new_parameter_prefixes: ClassVar[tuple[str, ...]] = ("model.swol_predictor.",)
    method_modules: ClassVar[tuple[str, ...]] = ("model.swol_predictor",)  # P_pred, trained in full under --peft

    def __init__(self, config, dataset_meta=None, **kwargs):
        super().__init__(config, **kwargs)
        config.validate_swol()  # the layers against the built VLM's depth (a hub LM's is known only now)
        if dataset_meta is not None:  # lerobot-train's make_policy passes the training dataset's metadata
            check_future_frames(config, episode_lengths(dataset_meta))
        width = self._language_model.config.hidden_size  # d, the VLM width
        predictor = Predictor(
            width, config.swol_predictor, config.swol_predictor_hidden_dim, config.swol_predictor_heads
        )
        self.model.swol_predictor = predictor.to(config.device)  # under `model.` like every PI0/PI05 weight

    def chunk_inference_spec(self):
        """Served as the base is (LeRobot's chunk server, RTC): the observation at t + c, which makes LeRobot's
        default refuse (`observation_delta_indices` samples two frames), is SWOL's training target only;
        `predict_action_chunk` is the base's on the current frame, and P_pred never runs there."""
        with self.config.current_frame_only():
            return super().chunk_inference_spec()

    def reads_final_prefix_stream(self) -> bool:
        """SWOL's input or target layer L is the prefix stream leaving the last VLM layer: that layer trains."""
        return self.config.swol_vlm_depth in self.config.swol_layers

    @property
    def _tokens_per_image(self) -> int:
        """Prefix tokens of one camera image: SigLIP's (image_size / patch_size)^2 patches."""
        vision = self.model.paligemma_with_expert.paligemma.config.vision_config
        return (vision.image_size // vision.patch_size) ** 2

    @property
    def _language_model(self):
        return self.model.paligemma_with_expert.paligemma.model.language_model

    def _base_forward(self, batch: dict[str, Tensor], reduction: str) -> tuple[Tensor, dict]:
        """The base's training loss: per sample (B,) here (pi0 / pi0.5 take `reduction="none"`)."""
        return super().forward(batch, reduction="none")

    def _perception_pass(self, images, img_masks, tokens, masks) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(embeddings, pad masks, 4-D attention mask, position ids) of the perception tokens alone."""
        embeddings, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks)
        return embeddings, pad_masks, *prefix_attention(pad_masks, att_masks)

    def _current_pad(self, batch: dict, future_pad: Tensor, images: slice) -> Tensor:
        """The perception tokens' pad mask at t. The prefix is [image tokens of every camera, language tokens,
        (anything LeRobot appends)]; the image tokens' masks are the same at t and t + c, the language's may
        differ (pi0.5's prompt carries state)."""
        language = batch[OBS_LANGUAGE_ATTENTION_MASK].bool()  # (B, L)
        current_pad = future_pad.clone()
        current_pad[:, images.stop : images.stop + language.shape[1]] = language
        return current_pad

    @torch.no_grad()
    def _auxiliary_pass(self, batch: dict, future: dict, target_layer: int) -> tuple[Tensor, Tensor, slice]:
        """Z^l_P' of the observation at t + c (stops after block l), its prefix pad mask (B, T) and where the
        image tokens are: the start of the prefix (every camera the model embeds, empty cameras included)."""
        images, img_masks = self._preprocess_images(future)
        tokens = future.get(OBS_LANGUAGE_TOKENS, batch[OBS_LANGUAGE_TOKENS])  # the same prompt unless state is in it
        masks = future.get(OBS_LANGUAGE_ATTENTION_MASK, batch[OBS_LANGUAGE_ATTENTION_MASK])
        embeddings, pad_masks, mask_4d, position_ids = self._perception_pass(images, img_masks, tokens, masks)
        target = run_vlm_layers(self._language_model, embeddings, 0, target_layer, mask_4d, position_ids)
        return target, pad_masks, slice(0, len(images) * self._tokens_per_image)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """L_base + w * L_SWOL; the output dict has both terms ("base_loss", "swol_loss") and "loss"."""
        future = split_future(batch)
        if not future:
            raise ValueError(
                "SWOL training batches need the observation at t + c under 'swol_future.<key>': train with the "
                "policy's own processors (they split LeRobot's two-frame `observation_delta_indices`)."
            )
        input_layer, target_layer = self.config.swol_layers
        # The no-grad pass at t + c runs first: with gradient checkpointing, nothing may run the model between
        # the base's forward and its backward, which recomputes that forward (pi0-FAST's recomputation then
        # saves other tensors than its forward did, and autograd refuses).
        target, future_pad, images = self._auxiliary_pass(batch, future, target_layer)
        with capture_stream(self._language_model, input_layer) as captured:  # Z^L_P of the base's own pass
            base_loss, loss_dict = self._base_forward(batch, reduction)
        current_pad = self._current_pad(batch, future_pad, images)  # (B, T_prefix)
        token_mask = current_pad & future_pad
        if self.config.swol_tokens == "image":
            token_mask[:, : images.start] = False
            token_mask[:, images.stop :] = False
        padded = future_is_pad(batch, list(self.config.input_features))
        sample_mask = torch.ones_like(token_mask[:, 0]) if padded is None else ~padded
        predictor = self.model.swol_predictor
        dtype = next(predictor.parameters()).dtype  # bfloat16 VLMs hand over bfloat16 streams
        perception = captured[0][:, : current_pad.shape[1]]  # pi0-FAST's pass continues with the action tokens
        prediction = predictor(perception.to(dtype), current_pad)
        swol_per_sample, swol = swol_loss(prediction, target, token_mask, sample_mask)
        weight = self.config.swol_weight
        loss_dict.update(base_loss=loss_dict["loss"], swol_loss=swol.item(), swol_samples=int(sample_mask.sum()))
        if reduction == "none":
            per_sample = base_loss + weight * swol_per_sample
            loss_dict["loss"] = per_sample.mean().item()
            check_finite_loss(self, loss_dict, count=False)  # the base's loss was checked (and counted) already
            return per_sample, loss_dict
        loss = base_loss.mean() + weight * swol
        loss_dict["loss"] = loss.item()
        check_finite_loss(self, loss_dict, count=False)
        return loss, loss_dict


def episode_lengths(dataset_meta) -> list[int]:
    """Frames per episode of a LeRobotDatasetMetadata."""
    return [int(length) for length in dataset_meta.episodes["length"]]


def check_future_frames(config, lengths: list[int]) -> None:
    """Refuse a future offset c that no sample reaches (SWOL would silently train as its base: every target
    frame t + c padded); warn when fewer than half of the frames have one."""
    offset = config.observation_delta_indices[-1]
    flag = "--policy.swol_future_offset" + (" (null: --policy.chunk_size)" if config.swol_future_offset is None else "")
    with_future = sum(max(0, length - offset) for length in lengths)
    if lengths and with_future == 0:
        raise ConfigError(
            f"`{flag}` gives c = {offset}, but the longest of the dataset's {len(lengths)} episodes has "
            f"{max(lengths)} frames: no sample has a frame at t + c, so SWOL's loss would never act. Choose c < "
            f"{max(lengths)}."
        )
    if lengths and with_future < sum(lengths) / 2:
        logger.warning("SWOL: only %d of %d frames have a frame at t + %d (`%s`); the rest train on the base "
                       "loss alone.", with_future, sum(lengths), offset, flag)  # fmt: skip


def add_swol_steps(preprocessor: PolicyProcessorPipeline, config, future_prompt: str | None,
                   tokenizer_name: str | None = None) -> PolicyProcessorPipeline:  # fmt: skip
    """Insert the future split right after the normalizer (so t + c is normalized like t) and, when the
    base's prompt carries state, the future prompt step right after it (`future_prompt`: the base's prompt
    format, "pi05" or "pi0_fast"; None: the prompt has no state)."""
    steps = list(preprocessor.steps)
    index = next(i for i, step in enumerate(steps) if isinstance(step, NormalizerProcessorStep)) + 1
    ndims = {key: len(feature.shape) for key, feature in config.input_features.items()}
    openpi = getattr(config, "prompt_style", "lerobot") == "openpi"
    new = [SWOLSplitFutureStep(feature_ndims=ndims)]
    if future_prompt:
        new.append(
            SWOLFuturePromptStep(
                prompt_format=future_prompt,
                tokenizer_name=tokenizer_name or config.text_tokenizer_name,
                max_length=config.tokenizer_max_length,
                max_state_dim=config.max_state_dim,
                lowercase_task=openpi,
                padding_side="left" if openpi else "right",  # pi0-FAST's openpi prompt (its prompt_style)
            )
        )
    preprocessor.steps = steps[:index] + new + steps[index:]
    return preprocessor
