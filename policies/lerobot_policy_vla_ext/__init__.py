"""LeRobot plugin entry point.

LeRobot's `register_third_party_plugins()` (called by lerobot-train, lerobot-eval, ...) imports every
installed distribution whose name starts with `lerobot_policy_`; importing this module registers our
policy types, env types and processor steps into LeRobot's registries.
"""

import lerobot_vla_ext.backbones.tokenizers  # noqa: F401  (registers the offline tokenizer step)
import lerobot_vla_ext.envs  # noqa: F401  (registers --env.type=vla_ext_metaworld, vla_ext_libero, ...)
import lerobot_vla_ext.transforms  # noqa: F401  (registers the lerobot_vla_ext_* processor steps)

from .configuration_gf_vla import GFVLAConfig
from .configuration_mvp import MVPConfig
from .configuration_swol_pi0 import SWOLPI0Config
from .configuration_swol_pi05 import SWOLPI05Config
from .configuration_vla_ext_pi0 import VLAExtPI0Config
from .configuration_vla_ext_pi05 import VLAExtPI05Config
from .processor_vla_ext_pi05 import TextPromptProcessorStep  # noqa: F401  (registers its step)

__all__ = ["GFVLAConfig", "MVPConfig", "SWOLPI0Config", "SWOLPI05Config", "VLAExtPI0Config", "VLAExtPI05Config"]
