"""Pre/post-processing for `gf_vla`: the pi0.5 pipeline of `vla_ext_pi05` (GateFlow needs no extra step)."""

from lerobot_vla_ext.checkpoints import from_pretrained_hook

from ..pi.processor_vla_ext_pi05 import make_vla_ext_pi05_pre_post_processors
from .configuration_gf_vla import GFVLAConfig


def make_gf_vla_pre_post_processors(config: GFVLAConfig, dataset_stats=None):
    """See `make_vla_ext_pi05_pre_post_processors`."""
    return make_vla_ext_pi05_pre_post_processors(config, dataset_stats)


make_gf_vla_pre_post_processors_from_pretrained = from_pretrained_hook(make_gf_vla_pre_post_processors)
