"""What the pi-family processor factories share (vla_ext_pi0, vla_ext_pi05, vla_ext_pi0fast and the types built on
them): LeRobot's relative-action step before the normalizer and, after the model, the same output pipeline as
LeRobot's pi0 / pi0.5 / pi0-FAST factories (unnormalize, absolute actions, cpu)."""

from typing import Any

from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    RelativeActionsProcessorStep,
    make_policy_processor_pipelines,
)

from lerobot_vla_ext.envs.render import with_render_check


def relative_actions_step(config) -> RelativeActionsProcessorStep:
    """LeRobot's RelativeActionsProcessorStep as its pi factories build it from the config."""
    return RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )


PrePipeline = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]]
PostPipeline = PolicyProcessorPipeline[PolicyAction, PolicyAction]


def pi_pipelines(
    config, input_steps: list[ProcessorStep], steps, relative_step: RelativeActionsProcessorStep
) -> tuple[PrePipeline, PostPipeline]:
    """The pre/post pipelines: `input_steps`, then unnormalize, absolute actions (undoing `relative_step`), cpu."""
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(
        input_steps=with_render_check(config, input_steps), output_steps=output_steps
    )
