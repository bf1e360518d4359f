"""LeRobot plugin entry point.

LeRobot's `register_third_party_plugins()` (called by lerobot-train, lerobot-eval, ...) imports every
installed distribution whose name starts with `lerobot_policy_`; importing this module registers our
policy types, env types and processor steps into LeRobot's registries. A plain Python script registers
them the same way, with one line before LeRobot reads a config of ours:

    import lerobot_policy_vla_ext  # registers gf_vla, swol_pi0, swol_pi05, mvp, vla_ext_pi0, vla_ext_oft, ...

The configs are imported here; the policy classes and processor factories (`GFVLAPolicy`,
`make_gf_vla_pre_post_processors`, ...) are importable from here too, loaded on first use so that the
CLIs' plugin import stays light.
"""

import lerobot_vla_ext.backbones.tokenizers  # noqa: F401  (registers the offline tokenizer step)
import lerobot_vla_ext.cli
import lerobot_vla_ext.envs  # noqa: F401  (registers --env.type=vla_ext_metaworld, vla_ext_libero, ...)
import lerobot_vla_ext.transforms  # noqa: F401  (registers the lerobot_vla_ext_* processor steps)

from .configuration_gf_vla import GFVLAConfig
from .configuration_mvp import MVPConfig
from .configuration_swol_oft import SWOLOFTConfig
from .configuration_swol_pi0 import SWOLPI0Config
from .configuration_swol_pi0fast import SWOLPI0FastConfig
from .configuration_swol_pi05 import SWOLPI05Config
from .configuration_vla_ext_oft import VLAExtOFTConfig
from .configuration_vla_ext_pi0 import VLAExtPI0Config
from .configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .configuration_vla_ext_pi05 import VLAExtPI05Config
from .processor_vla_ext_oft import ClipNormalizedProcessorStep  # noqa: F401  (registers its step)
from .processor_vla_ext_pi0fast import FASTActionTokenizerProcessorStep  # noqa: F401  (registers its step)
from .processor_vla_ext_pi05 import TextPromptProcessorStep  # noqa: F401  (registers its step)

lerobot_vla_ext.cli.install_one_line_errors()  # lerobot-train / lerobot-eval print our ConfigErrors as one line

_TYPES = (
    "gf_vla",
    "mvp",
    "swol_pi0",
    "swol_pi05",
    "swol_pi0fast",
    "swol_oft",
    "vla_ext_pi0",
    "vla_ext_pi05",
    "vla_ext_pi0fast",
    "vla_ext_oft",
)
_POLICIES = {"GFVLAPolicy": "gf_vla", "MVPPolicy": "mvp", "SWOLPI0Policy": "swol_pi0", "SWOLPI05Policy": "swol_pi05",
             "VLAExtPI0Policy": "vla_ext_pi0", "VLAExtPI05Policy": "vla_ext_pi05",
             "VLAExtPI0FastPolicy": "vla_ext_pi0fast", "SWOLPI0FastPolicy": "swol_pi0fast",
             "VLAExtOFTPolicy": "vla_ext_oft", "SWOLOFTPolicy": "swol_oft"}  # fmt: skip
_FACTORIES = {f"make_{name}_pre_post_processors": name for name in _TYPES}

__all__ = ["GFVLAConfig", "MVPConfig", "SWOLPI0Config", "SWOLPI05Config", "VLAExtPI0Config", "VLAExtPI05Config",
           "VLAExtPI0FastConfig", "SWOLPI0FastConfig", "VLAExtOFTConfig", "SWOLOFTConfig", *_POLICIES,
           *_FACTORIES]  # fmt: skip


def __getattr__(name: str):
    """The policy classes and processor factories, imported on first access (PEP 562)."""
    import importlib

    if name in _POLICIES:
        return getattr(importlib.import_module(f"{__name__}.modeling_{_POLICIES[name]}"), name)
    if name in _FACTORIES:
        return getattr(importlib.import_module(f"{__name__}.processor_{_FACTORIES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
