"""LeRobot plugin entry point.

LeRobot's `register_third_party_plugins()` (called by lerobot-train, lerobot-eval, ...) imports every
installed distribution whose name starts with `lerobot_policy_`; importing this module registers our
policy types, env types and processor steps into LeRobot's registries. A plain Python script registers
them the same way, with one line before LeRobot reads a config of ours:

    import lerobot_policy_vla_ext  # registers gf_vla, swol_pi0, swol_pi05, mvp, vla_ext_pi0, vla_ext_oft, ...

The configs are imported here; the policy classes and processor factories (`GFVLAPolicy`,
`make_gf_vla_pre_post_processors`, ...) are importable from here too, loaded on first use so that the
CLIs' plugin import stays light.

A folder per family, each with LeRobot's configuration / modeling / processor files per type and a README.md:
`pi/` (vla_ext_pi0, vla_ext_pi05, vla_ext_pi0fast and their shared code), `gf_vla/`, `swol/` (the four SWOL
types), `oft/` (vla_ext_oft), `mvp/`. The modules' 0.2.0 paths (`lerobot_policy_vla_ext.modeling_gf_vla`, ...)
still import, as the same modules (`_moved`).
"""

import sys

import lerobot_vla_ext.backbones.tokenizers  # noqa: F401  (registers the offline tokenizer step)
import lerobot_vla_ext.cli
import lerobot_vla_ext.envs  # noqa: F401  (registers --env.type=vla_ext_metaworld, vla_ext_libero, ...)
import lerobot_vla_ext.transforms  # noqa: F401  (registers the lerobot_vla_ext_* processor steps)

from ._moved import MovedModules
from .gf_vla.configuration_gf_vla import GFVLAConfig
from .mvp.configuration_mvp import MVPConfig
from .oft.configuration_vla_ext_oft import VLAExtOFTConfig
from .oft.processor_vla_ext_oft import ClipNormalizedProcessorStep  # noqa: F401  (registers its step)
from .pi.configuration_vla_ext_pi0 import VLAExtPI0Config
from .pi.configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .pi.configuration_vla_ext_pi05 import VLAExtPI05Config
from .pi.processor_vla_ext_pi0fast import FASTActionTokenizerProcessorStep  # noqa: F401  (registers its step)
from .pi.processor_vla_ext_pi05 import TextPromptProcessorStep  # noqa: F401  (registers its step)
from .swol.configuration_swol_oft import SWOLOFTConfig
from .swol.configuration_swol_pi0 import SWOLPI0Config
from .swol.configuration_swol_pi0fast import SWOLPI0FastConfig
from .swol.configuration_swol_pi05 import SWOLPI05Config

if not any(isinstance(finder, MovedModules) for finder in sys.meta_path):
    sys.meta_path.append(MovedModules())  # the 0.2.0 module paths (`_moved`)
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
_FAMILIES = {"gf_vla": "gf_vla", "mvp": "mvp", "swol_pi0": "swol", "swol_pi05": "swol", "swol_pi0fast": "swol",
             "swol_oft": "swol", "vla_ext_pi0": "pi", "vla_ext_pi05": "pi", "vla_ext_pi0fast": "pi",
             "vla_ext_oft": "oft"}  # fmt: skip

__all__ = ["GFVLAConfig", "MVPConfig", "SWOLPI0Config", "SWOLPI05Config", "VLAExtPI0Config", "VLAExtPI05Config",
           "VLAExtPI0FastConfig", "SWOLPI0FastConfig", "VLAExtOFTConfig", "SWOLOFTConfig", *_POLICIES,
           *_FACTORIES]  # fmt: skip


def __getattr__(name: str):
    """The policy classes and processor factories, imported on first access (PEP 562)."""
    import importlib

    if name in _POLICIES:
        policy_type = _POLICIES[name]
        return getattr(importlib.import_module(f"{__name__}.{_FAMILIES[policy_type]}.modeling_{policy_type}"), name)
    if name in _FACTORIES:
        policy_type = _FACTORIES[name]
        return getattr(importlib.import_module(f"{__name__}.{_FAMILIES[policy_type]}.processor_{policy_type}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
