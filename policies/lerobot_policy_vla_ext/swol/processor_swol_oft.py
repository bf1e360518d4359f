"""Pre/post-processing for `swol_oft`: the base's pipeline plus SWOL's future-frame split (training only)."""

from lerobot_vla_ext.checkpoints import from_pretrained_hook

from ..oft.processor_vla_ext_oft import make_vla_ext_oft_pre_post_processors
from .configuration_swol_oft import SWOLOFTConfig
from .swol_common import add_swol_steps


def make_swol_oft_pre_post_processors(config: SWOLOFTConfig, dataset_stats=None):
    """See `make_vla_ext_oft_pre_post_processors` and `add_swol_steps` (OFT's prompt has no state: the frame
    at t + c shares the prompt of t)."""
    preprocessor, postprocessor = make_vla_ext_oft_pre_post_processors(config, dataset_stats)
    return add_swol_steps(preprocessor, config, future_prompt=None), postprocessor


make_swol_oft_pre_post_processors_from_pretrained = from_pretrained_hook(make_swol_oft_pre_post_processors)
