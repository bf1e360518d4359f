"""`swol_pi0fast`: the base policy with SWOL's training loss (lerobot_vla_ext/methods/swol.py); inference is the
base's (autoregressive FAST decoding)."""

from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
from torch import Tensor

from ..pi.modeling_vla_ext_pi0fast import VLAExtPI0FastPolicy
from .configuration_swol_pi0fast import SWOLPI0FastConfig
from .swol_common import SWOLPolicy


class SWOLPI0FastPolicy(SWOLPolicy, VLAExtPI0FastPolicy):
    config_class = SWOLPI0FastConfig
    name = "swol_pi0fast"

    def __init__(self, config: SWOLPI0FastConfig, **kwargs):
        super().__init__(config, **kwargs)

    def _base_forward(self, batch: dict[str, Tensor], reduction: str) -> tuple[Tensor, dict]:
        """pi0-FAST's loss is the mean next-token cross-entropy over the batch's action tokens: one number, so a
        per-sample reduction cannot be had from it."""
        if reduction != "mean":
            raise ValueError(f"`swol_pi0fast` supports reduction='mean' only (pi0-FAST's loss), got {reduction!r}.")
        return super(SWOLPolicy, self).forward(batch)  # the base policy's (PI0FastPolicy.forward)

    def _perception_pass(self, images, img_masks, tokens, masks):
        """pi0-FAST's embedding of images + language (no action tokens) and its attention: bidirectional among
        the perception tokens, positions counted over real tokens, as in its training pass."""
        embeddings, pad_masks, att_2d, _, _ = self.model.embed_prefix_fast(images, img_masks, tokens, masks)
        mask_4d = prepare_attention_masks_4d(att_2d, dtype=embeddings.dtype)
        return embeddings, pad_masks, mask_4d, pad_masks.cumsum(dim=1) - 1
