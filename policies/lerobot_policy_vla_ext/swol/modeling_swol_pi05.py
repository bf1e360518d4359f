"""`swol_pi05`: the base policy with SWOL's training loss (lerobot_vla_ext/methods/swol.py); inference is the base's."""

from ..pi.modeling_vla_ext_pi05 import VLAExtPI05Policy
from .configuration_swol_pi05 import SWOLPI05Config
from .swol_common import SWOLPolicy


class SWOLPI05Policy(SWOLPolicy, VLAExtPI05Policy):
    config_class = SWOLPI05Config
    name = "swol_pi05"

    def __init__(self, config: SWOLPI05Config, **kwargs):
        super().__init__(config, **kwargs)
