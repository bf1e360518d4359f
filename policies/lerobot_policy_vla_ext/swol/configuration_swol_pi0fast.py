"""`swol_pi0fast`: `vla_ext_pi0fast` (LeRobot's pi0-FAST at any size) trained with the SWOL auxiliary loss.

Every base flag keeps working (the config subclasses the base's); SWOL adds the `swol_*` fields of
`SWOLConfigFields` and asks LeRobot for frames t and t + c of every observation key. The perception tokens
Z_P are the image and language tokens at the start of pi0-FAST's single causal sequence (the action tokens
after them are not perception); the paper's settings are configs/swol_pi0fast_paper.json (Table 5, and the
predictor of appendix C.3: one-layer MLP, width 2048 = the VLM's).
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from ..pi.configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .swol_common import SWOLConfigFields


@PreTrainedConfig.register_subclass("swol_pi0fast")
@dataclass
class SWOLPI0FastConfig(SWOLConfigFields, VLAExtPI0FastConfig):
    def __post_init__(self):
        super().__post_init__()
        self.validate_swol()
