"""`swol_oft`: the OFT-style policy with SWOL's training loss (lerobot_vla_ext/methods/swol.py); inference is the
base's (one parallel-decoding pass)."""

import torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor

from lerobot_vla_ext.backbones.vlm_layers import run_vlm_layers

from ..oft.modeling_vla_ext_oft import VLAExtOFTPolicy
from .configuration_swol_oft import SWOLOFTConfig
from .swol_common import SWOLPolicy


class SWOLOFTPolicy(SWOLPolicy, VLAExtOFTPolicy):
    config_class = SWOLOFTConfig
    name = "swol_oft"

    def __init__(self, config: SWOLOFTConfig, **kwargs):
        super().__init__(config, **kwargs)

    @property
    def _language_model(self):
        return self.model.language_model

    @torch.no_grad()
    def _auxiliary_pass(self, batch: dict, future: dict, target_layer: int) -> tuple[Tensor, Tensor, slice]:
        """Z^l_P' of the observation at t + c: OFT's whole sequence at t + c (patches, prompt, proprio, empty
        action slots, under the policy's attention) run to block l and cut to the perception tokens (with the
        proprio token under `sequence_layout="oft"`, where it sits among them); their pad mask; and where the
        patches are."""
        images = [future[key] for key in self.config.image_features]
        tokens = future.get(OBS_LANGUAGE_TOKENS, batch[OBS_LANGUAGE_TOKENS])
        masks = future.get(OBS_LANGUAGE_ATTENTION_MASK, batch[OBS_LANGUAGE_ATTENTION_MASK])
        state = future.get(OBS_STATE) if self.config.use_proprio else None
        sequence = self.model.embed(images, tokens, masks, state)
        target = run_vlm_layers(self._language_model, sequence.embeddings, 0, target_layer, sequence.mask_4d,
                                sequence.positions)  # fmt: skip
        cut = sequence.perception
        return target[:, :cut], sequence.pad[:, :cut], sequence.image_tokens

    def _current_pad(self, batch: dict, future_pad: Tensor, images: slice) -> Tensor:
        """OFT's prompt is the same at t and t + c (no state in it): the perception pad masks are too."""
        return future_pad.clone()
