"""Pre/post-processing for `swol_pi05`: the base's pipeline plus SWOL's future-frame steps (training only)."""

from lerobot_vla_ext.checkpoints import from_pretrained_hook

from ..pi.processor_vla_ext_pi05 import make_vla_ext_pi05_pre_post_processors
from .configuration_swol_pi05 import SWOLPI05Config
from .swol_common import add_swol_steps


def make_swol_pi05_pre_post_processors(config: SWOLPI05Config, dataset_stats=None):
    """See `make_vla_ext_pi05_pre_post_processors` and `add_swol_steps`."""
    preprocessor, postprocessor = make_vla_ext_pi05_pre_post_processors(config, dataset_stats)
    future_prompt = "pi05" if config.discrete_state_input else None
    return add_swol_steps(preprocessor, config, future_prompt=future_prompt), postprocessor


make_swol_pi05_pre_post_processors_from_pretrained = from_pretrained_hook(make_swol_pi05_pre_post_processors)
