"""`swol_pi05`: `vla_ext_pi05` (LeRobot's PI05 at any size) trained with the SWOL auxiliary loss.

Every base flag keeps working (the config subclasses the base's); SWOL adds the `swol_*` fields of
`SWOLConfigFields` and asks LeRobot for frames t and t + c of every observation key.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from ..pi.configuration_vla_ext_pi05 import VLAExtPI05Config
from .swol_common import SWOLConfigFields


@PreTrainedConfig.register_subclass("swol_pi05")
@dataclass
class SWOLPI05Config(SWOLConfigFields, VLAExtPI05Config):
    def __post_init__(self):
        super().__post_init__()
        self.validate_swol()
