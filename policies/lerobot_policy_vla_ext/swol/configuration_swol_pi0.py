"""`swol_pi0`: `vla_ext_pi0` (LeRobot's PI0 at any size) trained with the SWOL auxiliary loss.

Every base flag keeps working (the config subclasses the base's); SWOL adds the `swol_*` fields of
`SWOLConfigFields` and asks LeRobot for frames t and t + c of every observation key.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from ..pi.configuration_vla_ext_pi0 import VLAExtPI0Config
from .swol_common import SWOLConfigFields


@PreTrainedConfig.register_subclass("swol_pi0")
@dataclass
class SWOLPI0Config(SWOLConfigFields, VLAExtPI0Config):
    def __post_init__(self):
        super().__post_init__()
        self.validate_swol()
