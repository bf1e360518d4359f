"""Pre/post-processing for `swol_pi0fast`: the base's pipeline plus SWOL's future-frame steps (training only)."""

from lerobot_vla_ext.checkpoints import from_pretrained_hook

from ..pi.processor_vla_ext_pi0fast import make_vla_ext_pi0fast_pre_post_processors
from .configuration_swol_pi0fast import SWOLPI0FastConfig
from .swol_common import add_swol_steps


def make_swol_pi0fast_pre_post_processors(config: SWOLPI0FastConfig, dataset_stats=None):
    """See `make_vla_ext_pi0fast_pre_post_processors` and `add_swol_steps` (pi0-FAST's prompt carries the state,
    so the observation at t + c gets its own prompt)."""
    preprocessor, postprocessor = make_vla_ext_pi0fast_pre_post_processors(config, dataset_stats)
    tokenizer = config.text_tokenizer_name
    return add_swol_steps(preprocessor, config, future_prompt="pi0_fast", tokenizer_name=tokenizer), postprocessor


make_swol_pi0fast_pre_post_processors_from_pretrained = from_pretrained_hook(make_swol_pi0fast_pre_post_processors)
