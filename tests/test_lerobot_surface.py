"""Upgrade guard: every LeRobot internal we re-state, subclass around or call by name is pinned by the hash of
its source. A LeRobot release that changes one fails here with a message naming what moved and which of our
files mirrors it, instead of training a silently different model. After checking (and adapting) our code,
update the pin with the hash this test prints."""

from __future__ import annotations

import hashlib
import importlib
import inspect

import pytest
from lerobot import __version__ as lerobot_version

# LeRobot object (module:qualname) -> (sha256[:16] of its source at lerobot 0.7.1, what of ours depends on it).
# Re-read against 0.7.1 for our 0.2.0 (the table of that move: docs/lerobot_0_7.md).
PINNED = {
    "lerobot.policies.pi05.modeling_pi05:compute_layer_complete": (
        "f8e8cea54b8db802", "JointLayer.forward calls it per layer pair (lerobot_vla_ext/backbones/joint_layers.py)"),
    "lerobot.policies.pi0_fast.modeling_pi0_fast:PI0FastPytorch.sample_actions_fast": (
        "3c62dba362fa5b2f", "appends a BOS to the prompt, which prompt_style=openpi leaves out (embed_prefix_fast)"),
    "lerobot.policies.pi0_fast.modeling_pi0_fast:PI0FastPytorch.sample_actions_fast_kv_cache": (
        "a30157254c1183c1", "appends a BOS to the prompt, which prompt_style=openpi leaves out (embed_prefix_fast)"),
    "lerobot.policies.pi0_fast.modeling_pi0_fast:PI0FastPytorch.forward": (
        "06098beb5b05d6ce", "its loss over the action tokens: openpi's prompt heads them with the prompt's last token"),
    "lerobot.processor.tokenizer_processor:ActionTokenizerProcessorStep._tokenize_action": (
        "207cd10d0a3897f9", "heads the action tokens with a BOS, which prompt_style=openpi replaces"),
    "lerobot.policies.pi0.modeling_pi0:compute_layer_complete": (
        "8dfa969645afc85a", "JointLayer.forward calls it per layer pair for pi0 (backbones/joint_layers.py)"),
    "lerobot.policies.pi0.modeling_pi0:PaliGemmaWithExpertModel.forward": (
        "db44980101487fd6", "ConfigurableSizesMixin.joint_forward re-states its joint branch (backbones/pi_sizes.py)"),
    "lerobot.policies.pretrained:PreTrainedPolicy._save_pretrained": (
        "7a552515736e9c8d", "lerobot_vla_ext.sharding.save_weights re-states it (copies gathered views)"),
    "lerobot.distributed.factory:set_fsdp_wrap_modules": (
        "038b65469f534cc9", "reads type(policy)._fsdp_wrap_modules: declare_wrap_units (lerobot_vla_ext/sharding.py)"),
    "lerobot.distributed.utils:finalize_sharded_policy": (
        "02924cb6ff176a19", "registers our select_action / predict_action_chunk as FSDP2 forward methods"),
    "lerobot.policies.pi05.modeling_pi05:PaliGemmaWithExpertModel.__init__": (
        "850503bd72de9977", "ConfigurableSizesMixin.__init__ re-states it (lerobot_vla_ext/backbones/pi_sizes.py)"),
    "lerobot.policies.pi05.modeling_pi05:PaliGemmaWithExpertModel.forward": (
        "833edd58349ab944", "ConfigurableSizesMixin.joint_forward re-states its joint branch (backbones/pi_sizes.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch.__init__": (
        "d09f0a2ab6a744dc", "VLAExtPI05Pytorch.__init__ re-states it (pi_common.build_pi_backbone)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch.forward": (
        "9baeb7ec2b0e61cf", "GF-VLA's gate context runs inside it; SWOL reads its prefix stream (swol_common.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch.sample_actions": (
        "e8faa17d547bb7c6", "GFVLAPytorch.sample_actions re-states its prefix / KV building (modeling_gf_vla.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch.embed_prefix": (
        "428b39aefd629315", "GF-VLA's refinements and SWOL's auxiliary pass call it"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch.denoise_step": (
        "a693f6a05da72d76", "GFVLAPytorch.sample_actions integrates with it (modeling_gf_vla.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Pytorch._apply_checkpoint": (
        "92729f6322021e80", "GFVLAPytorch._apply_checkpoint wraps it (modeling_gf_vla.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Policy.__init__": (
        "8ce7d527231ac234", "ConfigurableSizesPolicy.__init__ re-states it (policies/.../pi_common.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Policy.forward": (
        "8adcedbc23d2f442", "GFVLAPolicy.forward pads A* as it does; SWOLPolicy wraps it (swol_common.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Policy.prepare_action": (
        "6489f0022263ccd6", "GFVLAPolicy.forward builds A* with it (modeling_gf_vla.py)"),
    "lerobot.policies.pi05.modeling_pi05:PI05Policy._prepare_memory_states": (
        "5676cb000eb95280", "GFVLAPolicy._own_prediction passes its states to the sampler (modeling_gf_vla.py)"),
    "lerobot.policies.pi05.modeling_pi05:get_gemma_config": (
        "878c40a8c3b55ed1", "gemma_config() takes LeRobot's variants from it (backbones/pi_sizes.py)"),
    "lerobot.policies.pi0.modeling_pi0:PaliGemmaWithExpertModel.__init__": (
        "850503bd72de9977", "ConfigurableSizesMixin.__init__ re-states it for pi0 (backbones/pi_sizes.py)"),
    "lerobot.policies.pi0.modeling_pi0:PI0Pytorch.__init__": (
        "f76381fc3be99422", "VLAExtPI0Pytorch.__init__ re-states it (modeling_vla_ext_pi0.py)"),
    "lerobot.policies.pi0.modeling_pi0:PI0Pytorch.forward": (
        "b364e7924fde410f", "SWOL captures its prefix stream (swol_common.py)"),
    "lerobot.policies.pi0.modeling_pi0:PI0Pytorch.embed_prefix": (
        "cbd016ee818e79a4", "SWOL's auxiliary pass calls it (swol_common.py)"),
    "lerobot.policies.pi0.modeling_pi0:PI0Policy.__init__": (
        "cf70f5278e633128", "ConfigurableSizesPolicy.__init__ re-states it (pi_common.py)"),
    "lerobot.policies.pi05.processor_pi05:make_pi05_pre_post_processors": (
        "7df590685f8c74be", "make_vla_ext_pi05_pre_post_processors re-states its steps (processor_vla_ext_pi05.py)"),
    "lerobot.policies.pi0.processor_pi0:make_pi0_pre_post_processors": (
        "b0557d858e9d3be9", "make_vla_ext_pi0_pre_post_processors re-states its steps (processor_vla_ext_pi0.py)"),
    "lerobot.policies.pi05.configuration_pi05:PI05Config.__post_init__": (
        "787d315b5ae6abcc", "check_pi_config re-states its checks (backbones/pi_sizes.py)"),
    "lerobot.policies.pi0.configuration_pi0:PI0Config.__post_init__": (
        "138624358a9861ac", "check_pi_config re-states its checks (backbones/pi_sizes.py)"),
    "lerobot.policies.pretrained:PreTrainedPolicy.from_pretrained": (
        "163c2dc71d4eb475", "ConfigurableSizesPolicy.from_pretrained calls it with a strict loader (pi_common.py)"),
    "lerobot.policies.pretrained:PreTrainedPolicy._load_weight_files": (
        "298c787d48f69aed", "ConfigurableSizesPolicy._load_as_safetensor is its single-file hook (pi_common.py)"),
    "lerobot.policies.pi_gemma:layernorm_forward": (
        "22289f03e05599a5", "joint_forward applies the final norms with it; GF-VLA's gate input (pi_sizes.py)"),
    "lerobot.policies.factory:_make_pretrained_processors_from_policy_config": (
        "96815360f53428f3", "what our make_<type>_pre_post_processors_from_pretrained take (checkpoints.py)"),
    "lerobot.processor.factory:load_pretrained_policy_processors": (
        "43c3cde44ec2d6d7", "pretrained_processors loads our rebuilt processors through it (checkpoints.py)"),
    "lerobot.processor.normalize_processor:NormalizerProcessorStep.state_dict": (
        "cd0d2402bbbfed3e", "saved_normalizer_stats reads its flat <feature>.<stat> keys (checkpoints.py)"),
    "lerobot.sim.integrations.gym:env_fns": (
        "6f1d0118d325b9da", "our envs' sim_settings() name its kwargs (lerobot_vla_ext/envs/common.py)"),
    "lerobot.sim.integrations.libero:canonical_observation": (
        "1a5188273929e007", "the LIBERO maker records frames through it (lerobot_vla_ext/data/libero.py)"),
    "lerobot.envs.utils:prepare_canonical_observation": (
        "14eed5ef23e2a403", "the LIBERO maker records frames through it (lerobot_vla_ext/data/libero.py)"),
    "lerobot.envs.configs:LiberoEnvConfig.sim_settings": (
        "b3b017ac67028545", "VlaExtLiberoEnvConfig.sim_settings returns it (lerobot_vla_ext/envs/libero.py)"),
    "lerobot.sim.integrations.libero:env_fns": (
        "60bb79f04b9613da", "the wrapped LIBERO env is one of its sub-envs (lerobot_vla_ext/envs/libero_gym.py)"),
    "lerobot.sim.integrations.libero:LiberoEnv.__init__": (
        "5ebf096e5d8d5d14", "InitialStateFromSeed sets its init_state_id (lerobot_vla_ext/envs/libero_gym.py)"),
    "lerobot.sim.integrations.libero:LiberoEnv.reset": (
        "95c9f26d5697a8bf", "InitialStateFromSeed: reset takes state init_state_id modulo the task's (libero_gym.py)"),
    "lerobot.sim.config:SimConfig.resolve": (
        "630c42453067c814", "the wrapped LIBERO env is described as LeRobot's (lerobot_vla_ext/envs/libero.py)"),
    "lerobot.sim.local_vector_env:LocalVectorEnv._read_descriptor": (
        "0b2365c395df2c0c", "GymCanonicalObservation declares the space it is described from (libero_gym.py)"),
    "lerobot.processor.converters:batch_to_transition": (
        "f68906363b193121", "the render check reads the env's info through it (lerobot_vla_ext/envs/render.py)"),
    "lerobot.processor.converters:transition_to_batch": (
        "ec1489e24b3307b8", "the env's render info reaches the policy's preprocessor through it (envs/render.py)"),
    "lerobot.scripts.lerobot_eval:rollout": (
        "b1c3eb835be631d5", "env preprocessor, then the policy's: where the render check runs (envs/render.py)"),
}  # fmt: skip


def _resolve(spec: str):
    module, qualname = spec.split(":")
    target = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    return target


def source_hash(spec: str) -> str:
    return hashlib.sha256(inspect.getsource(_resolve(spec)).encode()).hexdigest()[:16]


def check_pins(pins: dict[str, tuple[str, str]]) -> list[str]:
    """One message per pinned LeRobot object whose source is gone or differs from its pin."""
    problems = []
    for spec, (pinned, ours) in pins.items():
        try:
            current = source_hash(spec)
        except (ImportError, AttributeError) as error:
            problems.append(f"{spec} is gone in lerobot {lerobot_version} ({error}); {ours}.")
            continue
        if current != pinned:
            problems.append(
                f"{spec} changed in lerobot {lerobot_version} (pinned {pinned}, now {current}); {ours}: re-check "
                "it against LeRobot's new source, then update the pin."
            )
    return problems


def test_every_restated_lerobot_internal_is_unchanged():
    problems = check_pins(PINNED)
    assert not problems, "LeRobot moved under us:\n" + "\n".join(problems)


def test_the_guard_names_what_moved():
    spec = "lerobot.policies.pi05.modeling_pi05:compute_layer_complete"
    problems = check_pins({spec: ("0" * 16, "GateFlow's layer loop"), "lerobot.nowhere:thing": ("", "ours")})
    assert len(problems) == 2
    assert problems[0].startswith(f"{spec} changed in lerobot") and "GateFlow's layer loop" in problems[0]
    assert "lerobot.nowhere:thing is gone" in problems[1]


@pytest.mark.parametrize(
    "policy_type",
    [
        "vla_ext_pi0",
        "vla_ext_pi05",
        "gf_vla",
        "swol_pi0",
        "swol_pi05",
        "mvp",
        "vla_ext_pi0fast",
        "swol_pi0fast",
        "vla_ext_oft",
        "swol_oft",
    ],
)
def test_policy_init_annotates_its_config_class(policy_type):
    """LeRobot's factory tests read the `config` annotation of a policy's __init__ (issubclass checks)."""
    import typing

    import lerobot_policy_vla_ext  # noqa: F401  (registers the types)
    from lerobot.policies.factory import get_policy_class

    policy_cls = get_policy_class(policy_type)
    hint = typing.get_type_hints(policy_cls.__init__)["config"]
    assert hint is policy_cls.config_class and policy_cls.config_class.get_choice_name(hint) == policy_type
    # as LeRobot's policy tests read it: the signature's annotation itself, a class (not a postponed string)
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert isinstance(annotation, type) and issubclass(annotation, policy_cls.config_class), annotation


@pytest.mark.parametrize("policy_type", ["vla_ext_pi0", "vla_ext_pi05", "gf_vla", "swol_pi0", "swol_pi05"])
def test_lerobots_own_post_init_runs_for_our_pi_configs(policy_type, monkeypatch):
    """Our pi configs add to LeRobot's PI0Config / PI05Config.__post_init__ instead of skipping it."""
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    from lerobot_vla_ext.checks import ConfigError

    config_cls = PreTrainedConfig.get_choice_class(policy_type)
    base = PI05Config if issubclass(config_cls, PI05Config) else PI0Config
    calls = []
    original = base.__post_init__

    def recording(self):
        calls.append(type(self).__name__)
        original(self)

    monkeypatch.setattr(base, "__post_init__", recording)
    tiny = dict(paligemma_size="gemma_tiny", action_expert_size="gemma_tiny_expert", vision_variant="siglip_tiny")
    config_cls(**tiny, **({"swol_target_layer": 1} if policy_type.startswith("swol") else {}))
    assert calls == [config_cls.__name__]
    with pytest.raises(ConfigError, match=r"`--policy.paligemma_variant` must be one of \['gemma_2b', 'gemma_3"):
        config_cls(paligemma_variant="gemma_tiny")  # our sizes have their own field; LeRobot's names stay valid


def test_gf_vla_refuses_sampler_inputs_it_does_not_know():
    """A LeRobot that passes new inputs to sample_actions gets an error naming them, not a silent drop."""
    import torch
    from conftest import make_pi_config
    from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy

    model = GFVLAPolicy(make_pi_config("gf_vla")).model
    images, image_masks = [torch.zeros(1, 3, 32, 32)], [torch.ones(1, dtype=torch.bool)]
    tokens, token_masks = torch.zeros(1, 4, dtype=torch.long), torch.ones(1, 4, dtype=torch.bool)
    with pytest.raises(NotImplementedError, match=r"does not handle \['memory_tokens'\]"):
        model.sample_actions(images, image_masks, tokens, token_masks, states=None, memory_tokens=None)
