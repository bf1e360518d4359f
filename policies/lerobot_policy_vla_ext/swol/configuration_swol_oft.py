"""`swol_oft`: `vla_ext_oft` (the OpenVLA-OFT-style policy) trained with the SWOL auxiliary loss.

Every base flag keeps working (the config subclasses the base's); SWOL adds the `swol_*` fields of
`SWOLConfigFields` and asks LeRobot for frames t and t + c of every observation key. The perception tokens Z_P
are the patch and prompt tokens at the start of OFT's sequence; under OFT's bidirectional attention they also
see the (empty) action slots and the proprio token. The predictor is the paper's one-hidden-layer MLP at the LM
width (appendix C.3: 4096 for OpenVLA-OFT, i.e. Llama-2 7B's). The paper gives SWOL's target layer for pi0 only
(layer 9 of 18, Table 8); `swol_target_layer` keeps 9 here (of Llama-2's 32), see configs/swol_oft_paper.json.
"""

from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import PreTrainedConfig

from ..oft.configuration_vla_ext_oft import VLAExtOFTConfig
from .swol_common import SWOLConfigFields


@PreTrainedConfig.register_subclass("swol_oft")
@dataclass
class SWOLOFTConfig(SWOLConfigFields, VLAExtOFTConfig):
    def __post_init__(self):
        super().__post_init__()
        self.validate_swol()

    @property
    def swol_vlm_name(self) -> str:
        return self.language_model

    @property
    def swol_vlm_depth(self) -> int | None:
        """The LM's depth from its preset, saved config or local folder; None for a hub name not built yet (the
        config is parsed without the hub; the policy checks the layers once the LM is built)."""
        name = self.language_model
        if name not in self.backbone_configs and "/" in name and not Path(name).is_dir():
            return None
        return self.language_model_depth()
