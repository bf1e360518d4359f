"""LeRobot 0.7's chunk server (`lerobot.remote_inference.deployment.load_deployment`, what `lerobot-policy-server`
runs) and its RTC mode on our types: the SWOL types are served as their bases are, MVP with a memory is refused
by name, and GF-VLA's refinement runs under RTC's guidance, equal to PI05's when its gate is inactive."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import MVP_TINY_OPTIONS, make_pi_config, save_checkpoint, save_pi_checkpoint


def _deploy(checkpoint: Path, modes: tuple[str, ...] = ("chunk",), **rtc):
    """The chunk server's deployment of `checkpoint` on this CPU, its features read from the checkpoint."""
    from lerobot.inference.contracts import FeatureSpec
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.remote_inference.configs import ExecutionConfig, ModelConfig, ServerConfig
    from lerobot.remote_inference.deployment import load_deployment
    from lerobot.transport.zenoh import ZenohConfig

    saved = json.loads((checkpoint / "config.json").read_text())
    features = []
    for name, feature in saved["input_features"].items():
        shape = tuple(feature["shape"])
        if feature["type"] == "VISUAL":
            features.append(FeatureSpec(name, (shape[1], shape[2], shape[0]), "uint8", "rgb", semantics="test"))
        else:
            features.append(FeatureSpec(name, shape, "float32", semantics="test"))
    action = FeatureSpec("action", tuple(saved["output_features"]["action"]["shape"]), "float32", semantics="test",
                         names=tuple(saved.get("action_feature_names") or ()))  # fmt: skip
    execution = ExecutionConfig(supported_modes=list(modes), warmup_calls=1,
                                rtc=RTCConfig(**rtc) if rtc else RTCConfig(enabled=False))  # fmt: skip
    config = ServerConfig(deployment="test", model=ModelConfig(repo_or_path=str(checkpoint), device="cpu", tf32=None),
                          execution=execution, semantics="test", features=features, action_feature=action,
                          zenoh=ZenohConfig(listen_endpoints=["tcp/127.0.0.1:7447"]))  # never opened  # fmt: skip
    runner, _ = load_deployment(config)
    return runner


def _snapshot(runner, seed: int = 0):
    from lerobot.inference.contracts import ObservationSnapshot

    generator = np.random.default_rng(seed)
    features = {}
    for feature in runner.capabilities.features:
        if feature.kind == "rgb":
            features[feature.name] = generator.integers(0, 256, feature.shape, dtype=np.uint8)
        else:
            features[feature.name] = generator.uniform(-1, 1, feature.shape).astype(np.float32)
    return ObservationSnapshot(features, 0.0, "reach the goal", observation_id="obs")


SERVED = {  # each SWOL type, as users save it
    "swol_pi0": lambda dataset, path: save_pi_checkpoint("swol_pi0", dataset, path),
    "swol_pi05": lambda dataset, path: save_pi_checkpoint("swol_pi05", dataset, path),
    "swol_oft": lambda dataset, path: _oft_checkpoint("swol_oft", dataset, path),
}


def _oft_checkpoint(policy_type: str, dataset, path: Path) -> Path:
    from lerobot.policies.factory import make_policy_config
    from test_oft import TINY

    return save_checkpoint(make_policy_config(policy_type, **dict(TINY, swol_target_layer=1)), dataset, path)


@pytest.mark.parametrize("policy_type", sorted(SERVED))
def test_swol_types_are_served_as_their_bases(policy_type, metaworld_dataset, tmp_path):
    """LeRobot's default refuses a policy sampling two frames; SWOL's second frame (t + c) is a training target,
    so the server takes it and returns the policy's own chunk for the current observation."""
    checkpoint = SERVED[policy_type](metaworld_dataset, tmp_path / policy_type)
    runner = _deploy(checkpoint)
    assert runner.capabilities.prediction_steps == runner.policy.config.chunk_size
    snapshot = _snapshot(runner)
    torch.manual_seed(0)
    served = runner.predict(snapshot).canonical_actions
    torch.manual_seed(0)  # the same chunk straight from the policy, through the same processors
    direct = runner.postprocessor(runner.policy.predict_action_chunk(runner.preprocessor(runner._batch(snapshot))))
    assert served.shape == (runner.policy.config.n_action_steps, 4)
    torch.testing.assert_close(served, direct[0, : served.shape[0]].float(), rtol=0, atol=1e-6)
    assert runner.policy.config.observation_delta_indices[-1] > 0  # training still samples t + c


def test_mvp_with_a_memory_is_refused_by_name_and_without_one_served(metaworld_dataset, tmp_path):
    from lerobot.policies.factory import make_policy_config

    options = dict(MVP_TINY_OPTIONS, action_layout="xyz_gripper")
    remembering = save_checkpoint(make_policy_config("mvp", **options), metaworld_dataset, tmp_path / "memory")
    with pytest.raises(ValueError, match=r"`mvp` with --policy.history_length=2 cannot be served in chunks"):
        _deploy(remembering)
    memoryless = save_checkpoint(make_policy_config("mvp", **dict(options, history_length=0)), metaworld_dataset,
                                 tmp_path / "none")  # fmt: skip
    runner = _deploy(memoryless)
    assert runner.predict(_snapshot(runner)).canonical_actions.shape == (options["n_action_steps"], 4)


@pytest.mark.slow
def test_gf_vla_refines_under_rtc_guidance_as_pi05_does(metaworld_dataset, tmp_path):
    """Through the server's RTC mode: with E at its zero init every refinement re-integrates from the same noise
    and gives a_0 again, so GF-VLA's guided chunk is PI05's guided chunk on the same weights; and the guidance
    acts (a continuation changes the chunk)."""
    from lerobot.inference.contracts import ExecutionMode

    pi05 = save_pi_checkpoint("vla_ext_pi05", metaworld_dataset, tmp_path / "pi05")
    gf = tmp_path / "gf_vla"
    save_checkpoint(make_pi_config("gf_vla", input_features={}, output_features={}, pretrained_path=str(pi05),
                                   discrete_state_input=True), metaworld_dataset, gf)  # PI05's prompt  # fmt: skip
    rtc = dict(enabled=True, mode="guided", execution_horizon=3)
    runners = {name: _deploy(path, ("chunk", "rtc_guided"), **rtc) for name, path in (("pi05", pi05), ("gf", gf))}
    gf_runner = runners["gf"]
    snapshot = _snapshot(gf_runner)
    chunks = {}
    for name, runner in runners.items():
        torch.manual_seed(1)
        first = runner.predict(snapshot, mode=ExecutionMode.RTC_GUIDED)
        torch.manual_seed(2)
        guided = runner.predict(snapshot, mode=ExecutionMode.RTC_GUIDED, inference_delay=1,
                                model_continuation=first.model_actions[2:])  # fmt: skip
        torch.manual_seed(2)
        plain = runner.predict(snapshot, mode=ExecutionMode.RTC_GUIDED, inference_delay=0)
        chunks[name] = (guided.canonical_actions, plain.canonical_actions)
    torch.testing.assert_close(chunks["gf"][0], chunks["pi05"][0], rtol=0, atol=1e-6)
    assert not torch.allclose(chunks["gf"][0], chunks["gf"][1])  # the continuation guided the chunk
    assert len(gf_runner.policy.model.refinement_telemetry) == gf_runner.policy.config.refinement_iterations
