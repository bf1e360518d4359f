"""`swol_pi0`: the base policy with SWOL's training loss (lerobot_vla_ext/methods/swol.py); inference is the base's."""

from ..pi.modeling_vla_ext_pi0 import VLAExtPI0Policy
from .configuration_swol_pi0 import SWOLPI0Config
from .swol_common import SWOLPolicy


class SWOLPI0Policy(SWOLPolicy, VLAExtPI0Policy):
    config_class = SWOLPI0Config
    name = "swol_pi0"

    def __init__(self, config: SWOLPI0Config, **kwargs):
        super().__init__(config, **kwargs)
