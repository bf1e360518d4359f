"""Pre/post-processing for `swol_pi0`: the base's pipeline plus SWOL's future-frame steps (training only)."""

from lerobot_vla_ext.checkpoints import from_pretrained_hook

from ..pi.processor_vla_ext_pi0 import make_vla_ext_pi0_pre_post_processors
from .configuration_swol_pi0 import SWOLPI0Config
from .swol_common import add_swol_steps


def make_swol_pi0_pre_post_processors(config: SWOLPI0Config, dataset_stats=None):
    """See `make_vla_ext_pi0_pre_post_processors` and `add_swol_steps`."""
    preprocessor, postprocessor = make_vla_ext_pi0_pre_post_processors(config, dataset_stats)
    return add_swol_steps(preprocessor, config, future_prompt=None), postprocessor


make_swol_pi0_pre_post_processors_from_pretrained = from_pretrained_hook(make_swol_pi0_pre_post_processors)
