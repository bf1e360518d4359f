"""Hub-shaped fixtures: local folders laid out as the real hub artifacts, at tiny sizes, made offline.

`pi_base_checkpoint(folder, "pi0" | "pi05", dataset)` is a `lerobot/pi0_base`- / `lerobot/pi05_base`-shaped
checkpoint: the file names LeRobot writes (config.json, model.safetensors, policy_preprocessor.json,
policy_postprocessor.json and their state files), the config written by LeRobot's own `PI0Config` /
`PI05Config` (`"type": "pi0"` / `"pi05"`), the processors built and saved by LeRobot's own
`make_pi0_pre_post_processors` / `make_pi05_pre_post_processors` (tokenizer name
"google/paligemma-3b-pt-224" recorded, as on the hub), and weights under LeRobot's parameter names.

What differs from the real artifact, and why that cannot hide a bug:
- The weights are tiny (gemma_tiny + gemma_tiny_expert + siglip_tiny, 32 px), while the config says what
  LeRobot's config always says (`paligemma_variant` gemma_2b, `action_expert_variant` gemma_300m, 224 px):
  LeRobot's config cannot hold other sizes. Our types never build from the checkpoint's config (the user's
  `--policy.type` config decides the sizes) and load its weights strictly by name, so every parameter name
  and shape our code reads is real; only the numbers of layers and widths are smaller.
- The tokenizer LeRobot's factory loads while saving the processors is our offline byte tokenizer (the hub
  is unreachable): the saved JSON records only the name, so the files are byte for byte what LeRobot writes.
- The real pi0_base / pi05_base hold normalization stats of their pretraining mix; these hold the test
  dataset's. lerobot-train replaces them by the training dataset's in both cases.
"""

from __future__ import annotations

import json
from pathlib import Path
from unittest import mock

from safetensors.torch import save_model

PI_TINY_SIZES = dict(
    paligemma_size="gemma_tiny",
    action_expert_size="gemma_tiny_expert",
    vision_variant="siglip_tiny",
    tokenizer_name="lerobot_vla_ext/byte-tokenizer",
    image_resolution=(32, 32),
    dtype="float32",
    tokenizer_max_length=64,
    chunk_size=5,
    n_action_steps=5,
    device="cpu",
)  # the sizes of conftest.PI_TINY_FLAGS


class _OfflineAutoTokenizer:
    """What LeRobot's TokenizerProcessorStep calls to load "google/paligemma-3b-pt-224": the byte tokenizer."""

    @staticmethod
    def from_pretrained(name, *args, **kwargs):
        from lerobot_vla_ext.backbones.tokenizers import make_byte_tokenizer

        return make_byte_tokenizer()


def pi_base_checkpoint(folder: Path, kind: str, dataset) -> Path:
    """A `lerobot/{kind}_base`-shaped checkpoint for `dataset`'s features (module docstring)."""
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs import FeatureType
    from lerobot.policies.factory import make_policy_config
    from lerobot.utils.feature_utils import dataset_to_policy_features

    if kind == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as LeRobotConfig
        from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors as lerobot_processors
    else:
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as LeRobotConfig
        from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors as lerobot_processors
    features = dataset_to_policy_features(dataset.meta.features)
    split = dict(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
    )
    ours = make_policy_config(f"vla_ext_{kind}", **PI_TINY_SIZES, **split)
    from lerobot.policies.factory import get_policy_class

    policy = get_policy_class(ours.type)(ours)
    folder.mkdir(parents=True)
    save_model(policy, str(folder / "model.safetensors"))  # as PreTrainedPolicy._save_pretrained does
    config = LeRobotConfig(**split, device="cpu")
    config._save_pretrained(folder)
    with mock.patch("lerobot.processor.tokenizer_processor.AutoTokenizer", _OfflineAutoTokenizer):
        preprocessor, postprocessor = lerobot_processors(config, dataset_stats=dataset.meta.stats)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    assert json.loads((folder / "config.json").read_text())["type"] == kind
    return folder
