"""A checkpoint loaded as `lerobot-eval` loads it, and dataset frames turned into the inputs it sees at
evaluation: what the analysis tools (probes, attention shares, replay) share. A tool, not the core library,
because loading a checkpoint imports the plugin (it registers our policy types)."""

from __future__ import annotations

from pathlib import Path


def load_checkpoint(path: str | Path, device: str = "cpu"):
    """(config, policy in eval mode, preprocessor, postprocessor) of a checkpoint's pretrained_model folder,
    loaded as `lerobot-eval` loads it (LeRobot's factory, the checkpoint's own saved processors)."""
    import lerobot_policy_vla_ext  # noqa: F401  (registers our types)
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(path)
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=path)
    return config, policy.eval(), preprocessor, postprocessor


def check_dataset_fits(config, dataset, checkpoint) -> None:
    """Refuse, in one line naming both shapes, a dataset whose state or action shape is not the checkpoint's, or
    that lacks one of its cameras: before any frame reaches the model (else the first matmul fails with "The
    size of tensor a (7) must match the size of tensor b (4)"). Images may differ in size: the policy's
    processors resize them."""
    features = dataset.meta.features
    for key, feature in {**config.input_features, **config.output_features}.items():
        if key not in features:
            have = sorted(name for name in features if name.startswith(("observation.", "action")))
            raise ValueError(f"{checkpoint} reads `{key}`, which the dataset {dataset.root} lacks (it has {have}).")
        if feature.type.name != "VISUAL" and tuple(features[key]["shape"]) != tuple(feature.shape):
            raise ValueError(f"{checkpoint} was trained on `{key}` of shape {tuple(feature.shape)}, the dataset "
                             f"{dataset.root} has {tuple(features[key]['shape'])}: use the dataset it was trained "
                             "on, or one with the same robot.")  # fmt: skip


def evaluation_inputs(preprocessor, raw: dict) -> dict:
    """`raw` (a collated batch of dataset frames) through a checkpoint's saved preprocessor as evaluation sees
    it: no SO(3) augmentation, no autograd."""
    import torch

    from lerobot_vla_ext.transforms import set_so3_training

    set_so3_training(preprocessor, False)
    with torch.no_grad():
        return preprocessor(dict(raw))
