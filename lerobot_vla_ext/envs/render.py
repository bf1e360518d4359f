"""How a MetaWorld dataset of ours was rendered, checked when lerobot-eval runs a checkpoint trained on it.

LeRobot 0.7's lerobot-eval checks a checkpoint's feature names and shapes against the env
(`validate_checkpoint`), not what the images show: a policy trained on frames of `--camera_name corner`
evaluates on `corner2` with rc 0. Neither the env config nor the policy sees the other's config; what both see
is the observation batch. So the env writes what it renders into the batch's `info` (its env processor,
`EnvConfig.get_env_processors`: `RenderInfoStep`), and our policies' preprocessor, which recorded the training
data's options from the dataset's maker record when it was built (`RenderCheckStep`, saved with the
checkpoint), refuses a difference at the first step, naming the flags, both values and what to pass.

Checked for our policy types (their pipelines hold the check) in our env types; LeRobot's own policies trained
on our data get the same flags from the checkpoint's card (`lerobot_vla_ext.cards.eval_flags_of_the_data`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.maker_record import MAKER_RECORD, read_maker_record

INFO_KEY = "vla_ext_render"  # the batch's info entry the env writes
# maker option -> the env flag that renders it (lerobot-vla-data metaworld and --env.type=vla_ext_metaworld)
ENV_FLAGS = {
    "camera_name": "--env.camera_name",
    "image_height": "--env.observation_height",
    "image_width": "--env.observation_width",
    "fast_render": "--env.fast_render",
}


def metaworld_maker_options(config) -> dict[str, Any]:
    """The maker options of the dataset lerobot-train passes `config` (LeRobot 0.7's `_runtime_dataset_meta`),
    from its maker record, when it is MetaWorld data of `lerobot-vla-data`; {} for other data or outside
    training."""
    meta = getattr(config, "_runtime_dataset_meta", None)
    if meta is None or not (Path(meta.root) / MAKER_RECORD).is_file():
        return {}
    try:
        made = read_maker_record(meta.root)
    except ValueError:
        return {}
    return made.get("options", {}) if made.get("maker") == "metaworld" else {}


def render_options_of_the_data(config) -> dict[str, Any]:
    """The render options (`ENV_FLAGS`' names) of the MetaWorld data `config` trains on; {} for other data."""
    options = metaworld_maker_options(config)
    return {name: options[name] for name in ENV_FLAGS if name in options}


@ProcessorStepRegistry.register(name="lerobot_vla_ext_render_info")
@dataclass
class RenderInfoStep(ProcessorStep):
    """Env side: writes `render` (maker option names, as `ENV_FLAGS`) into the transition's info."""

    render: dict[str, Any] = field(default_factory=dict)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        transition[TransitionKey.INFO] = {**(transition.get(TransitionKey.INFO) or {}), INFO_KEY: dict(self.render)}
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"render": self.render}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="lerobot_vla_ext_render_check")
@dataclass
class RenderCheckStep(ProcessorStep):
    """Policy side: refuses observations rendered otherwise than the training data (`trained_on`, empty for data
    without a record). Batches without the env's info (training, LeRobot's own envs) pass unchecked."""

    trained_on: dict[str, Any] = field(default_factory=dict)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        rendered = (transition.get(TransitionKey.INFO) or {}).get(INFO_KEY)
        if self.trained_on and isinstance(rendered, dict):
            differ = [name for name, value in self.trained_on.items() if name in rendered and rendered[name] != value]
            if differ:
                shown = ", ".join(f"{ENV_FLAGS[n]}={_flag(rendered[n])} (data: {_flag(self.trained_on[n])})"
                                  for n in differ)  # fmt: skip
                fix = " ".join(f"{ENV_FLAGS[n]}={_flag(self.trained_on[n])}" for n in differ)
                raise ConfigError(
                    f"This env renders {shown}: the checkpoint was trained on data rendered otherwise, and would be "
                    f"evaluated on images it never saw. Evaluate with {fix}."
                )
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"trained_on": self.trained_on}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _flag(value) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def with_render_check(config, input_steps: list[ProcessorStep]) -> list[ProcessorStep]:
    """A preprocessor's steps with the check first, recording the options of the data `config` trains on."""
    return [RenderCheckStep(trained_on=render_options_of_the_data(config)), *input_steps]
