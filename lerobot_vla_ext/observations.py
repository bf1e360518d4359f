"""Inference inputs against the features a checkpoint was trained on: refused when they differ.

A checkpoint records its input features (config.json `input_features`: each camera's (C, H, W), the state
dim). pi0 / pi0.5 resize images to their `image_resolution` and pad the state to `max_state_dim` inside the
model, and MVP resizes for its encoders, so an env that gives 64 px images to a policy trained on 32 px ones,
or a 7-D state to one trained on 4-D, runs without a word and reports numbers of another task. Our policies
check each inference batch (`select_action`, `predict_action_chunk`) and refuse with both shapes. No
adaptation: resizing or padding silently is exactly what hides the mismatch; the env's own flags (e.g.
`--env.observation_height/width` of `vla_ext_metaworld`) make it match. Keys the checkpoint does not know
are ignored (an env may give more than a policy reads); a key it was trained on must be there.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from lerobot_vla_ext.checks import ConfigError


def check_inference_batch(
    batch: Mapping[str, Tensor], input_features: Mapping, policy_type: str, frames: Mapping[str, int] | None = None
) -> None:
    """Refuse a preprocessed inference batch whose observations differ from `input_features` (module docstring).

    Image and state features are compared per sample (the leading batch dim dropped); the language tokens,
    which our processors add, are not among a checkpoint's input features. `frames`: the keys a policy stacks
    past frames of (LeRobot pi0.5's visual and proprioceptive memory), with their frame count: those may also
    come as (frames, *shape) per sample.
    """
    missing = [key for key in input_features if key not in batch]
    if missing:
        given = sorted(key for key in batch if key.startswith("observation."))
        raise ConfigError(f"The env gives {given} but this `{policy_type}` checkpoint was trained on {missing} "
                          "too (config.json input_features): map the env's keys with --rename_map or use an env "
                          "with these observations.")  # fmt: skip
    wrong = {}
    frames = frames or {}
    for key, feature in input_features.items():
        value = batch[key]
        if not isinstance(value, Tensor):
            continue
        allowed = [tuple(feature.shape)] + ([(frames[key], *feature.shape)] if key in frames else [])
        if tuple(value.shape[1:]) not in allowed:
            wrong[key] = (tuple(value.shape[1:]), allowed[-1])
    if wrong:
        listed = "; ".join(f"`{key}` is {got} from the env, {want} in training" for key, (got, want) in wrong.items())
        raise ConfigError(f"Observations do not match this `{policy_type}` checkpoint's input features: {listed}. "
                          "Make the env give the training shapes (e.g. --env.observation_height / "
                          "--env.observation_width); nothing is resized or padded silently.")  # fmt: skip
