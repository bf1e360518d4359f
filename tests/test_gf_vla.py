"""gf_vla: GateFlow inside PI05 (zero-init equality, gradients, gate modes, refinement, loading, errors)."""

import logging
import zlib

import pytest
import torch
from conftest import PI_ACTION, PI_CHUNK, make_pi_batch, make_pi_config
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch
from lerobot_policy_vla_ext.gf_vla.configuration_gf_vla import GFVLAConfig
from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy, GFVLAPytorch
from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy, VLAExtPI05Pytorch
from safetensors.torch import load_file, save_file
from torch import nn

from lerobot_vla_ext.backbones.pi_sizes import count_parameters
from lerobot_vla_ext.checks import ConfigError

PALIGEMMA, BYTE = "google/paligemma-3b-pt-224", "lerobot_vla_ext/byte-tokenizer"
GATEFLOW_KEYS = {
    "model.warmup.steps",
    "model.gateflow.directions",
    *(f"model.gateflow.{m}.{p}" for m in ("p_obs", "p_act", "enhance.0", "enhance.2") for p in ("weight", "bias")),
}


def make_pair(seed: int = 0, **gf_overrides) -> tuple[VLAExtPI05Policy, GFVLAPolicy]:
    """A tiny PI05 and a GF-VLA holding the same PI05 weights (GateFlow freshly initialized)."""
    torch.manual_seed(seed)
    base = VLAExtPI05Policy(make_pi_config("vla_ext_pi05"))
    gf = GFVLAPolicy(make_pi_config("gf_vla", **gf_overrides))
    missing, unexpected = gf.load_state_dict(base.state_dict(), strict=False)
    assert set(missing) == GATEFLOW_KEYS and not unexpected
    gf.model.train_steps.fill_(10_000)  # past the warmup: full gamma
    return base, gf


def activate_enhancement(policy: GFVLAPolicy, seed: int = 1) -> None:
    """Give E a non-zero last layer (as training would)."""
    torch.manual_seed(seed)
    nn.init.normal_(policy.model.gateflow.enhance[-1].weight, std=0.5)


def loss(policy, batch, seed: int = 7) -> torch.Tensor:
    policy.train()
    torch.manual_seed(seed)
    return policy.forward(batch)[0]


def chunk(policy, batch, seed: int = 7) -> torch.Tensor:
    policy.eval()
    torch.manual_seed(seed)
    noise = torch.randn(batch["action"].shape[0], PI_CHUNK, policy.config.max_action_dim)
    return policy.predict_action_chunk(batch, noise=noise)


def test_defaults_are_table_4():
    config = GFVLAConfig()
    assert (config.num_projections, config.gamma, config.temperature) == (32, 0.4, 1.0)
    assert (config.refinement_iterations, config.refinement_warmup_steps) == (2, 1000)
    assert (config.chunk_size, config.n_action_steps, config.dtype) == (10, 10, torch.bfloat16)
    assert config.discrete_state_input is False
    assert (config.optimizer_lr, config.scheduler_warmup_steps, config.optimizer_grad_clip_norm) == (5e-5, 10_000, 1.0)
    assert (config.paligemma_variant, config.action_expert_variant, config.vision_variant) == (
        "gemma_2b",
        "gemma_300m",
        "siglip_so400m",
    )
    assert config.gate_mode == "transport" and config.action_pooling == "mean" and config.gate_scope == "batch"
    assert config.resolved_gate_layer == 17  # -1: the input of the last of gemma_2b's 18 layers


def _shapes(module: nn.Module) -> dict:
    return {name: (tuple(t.shape), t.dtype) for name, t in module.state_dict().items()}


def test_default_sizes_build_lerobot_pi05_module_tree_on_meta():
    """Same parameter names, shapes and dtypes as LeRobot's PI05 (so pi05_base loads), plus GateFlow's."""
    with torch.device("meta"):
        reference = _shapes(PI05Pytorch(PI05Config()))
        ours = _shapes(VLAExtPI05Pytorch(make_pi_config("vla_ext_pi05", **_lerobot_sizes())))
        gateflow = _shapes(GFVLAPytorch(make_pi_config("gf_vla", **_lerobot_sizes())))
    assert ours == reference
    assert {f"model.{k}" for k in set(gateflow) - set(reference)} == GATEFLOW_KEYS
    assert all(gateflow[k] == reference[k] for k in reference)


def _lerobot_sizes() -> dict:
    return dict(
        paligemma_variant="gemma_2b",
        action_expert_variant="gemma_300m",
        paligemma_size=None,  # LeRobot's sizes of those variants
        action_expert_size=None,
        vision_variant="siglip_so400m",
        text_tokenizer_name="google/paligemma-3b-pt-224",
        image_resolution=(224, 224),
        dtype=torch.float32,  # PI05Config's default
        chunk_size=50,
        n_action_steps=50,
    )


def test_tiny_config_is_well_under_10m_parameters():
    base, gf = make_pair()
    assert count_parameters(base) < 1_000_000
    assert count_parameters(gf) - count_parameters(base) == sum(p.numel() for p in gf.model.gateflow.parameters())


def test_zero_initialized_gf_vla_is_exactly_pi05():
    """E starts at zero: same training loss and same actions as PI05 for the same weights and noise."""
    base, gf = make_pair()
    batch = make_pi_batch()
    assert torch.equal(loss(base, batch), loss(gf, batch))
    assert torch.equal(chunk(base, batch), chunk(gf, batch))  # a_0 and both refinements
    base.reset(), gf.reset()
    for _ in range(PI_CHUNK + 1):  # through the action queue, across one re-plan
        torch.manual_seed(3)
        expected = base.select_action(batch)
        torch.manual_seed(3)
        assert torch.equal(gf.select_action(batch), expected)


@pytest.mark.parametrize("options", [{"rtc_training_max_delay": 2}, {"use_proprioceptive_memory": True}],
                         ids=["training-time RTC", "proprioceptive memory"])  # fmt: skip
def test_zero_initialized_gf_vla_is_exactly_pi05_with_pi05s_new_inputs(options):
    """LeRobot 0.7's pi0.5 inputs: the clean action prefix of training-time RTC (`prefix_mask`) and MEM's state
    tokens (`states` / `state_masks`, in the prefix the gate reads) give GF-VLA PI05's loss and actions."""
    torch.manual_seed(0)
    base = VLAExtPI05Policy(make_pi_config("vla_ext_pi05", **options))
    gf = GFVLAPolicy(make_pi_config("gf_vla", **options))
    gf.load_state_dict(base.state_dict(), strict=False)
    gf.model.train_steps.fill_(10_000)
    batch = make_pi_batch()
    assert torch.equal(loss(base, batch), loss(gf, batch))
    assert torch.equal(chunk(base, batch), chunk(gf, batch))
    if options.get("use_proprioceptive_memory"):  # the state reaches the prefix: another state, another chunk
        other = dict(batch, **{"observation.state": batch["observation.state"] + 0.5})
        base.reset(), gf.reset()
        assert not torch.equal(chunk(gf, other), chunk(gf, batch))


def test_gradients_reach_e_p_obs_and_p_act():
    _, gf = make_pair()
    activate_enhancement(gf)
    loss(gf, make_pi_batch()).backward()
    gateflow = gf.model.gateflow
    for name, module in [("E[0]", gateflow.enhance[0]), ("E[2]", gateflow.enhance[2]),
                         ("P_obs", gateflow.p_obs), ("P_act", gateflow.p_act)]:  # fmt: skip
        assert module.weight.grad is not None and module.weight.grad.abs().sum() > 0, name
    # ... and through H^ into the VLM layers below the gate
    first_layer = gf.model.paligemma_with_expert.paligemma.model.language_model.layers[0]
    assert first_layer.mlp.up_proj.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("mode", ["transport", "fixed", "random", "off"])
def test_each_gate_mode(mode):
    base, gf = make_pair(gate_mode=mode)
    activate_enhancement(gf)
    batch = make_pi_batch()
    value = loss(gf, batch)
    _, output = gf.forward(batch)
    assert {"loss", "gateflow/gate_mean", "gateflow/enhancement_norm", "gateflow/gamma"} <= set(output)
    assert ("gateflow/wasserstein" in output) == (mode == "transport")
    if mode == "off":  # no enhancement at all: PI05's loss even with E non-zero, and no refinement
        assert torch.equal(value, loss(base, batch)) and output["gateflow/enhancement_norm"] == 0
        assert torch.equal(chunk(gf, batch), chunk(base, batch))
    else:
        assert not torch.equal(value, loss(base, batch)) and output["gateflow/enhancement_norm"] > 0
    if mode == "fixed":
        assert output["gateflow/gate_mean"] == 0.5
    if mode == "transport":
        w = output["gateflow/wasserstein"]
        assert output["gateflow/gate_mean"] == pytest.approx(torch.exp(torch.tensor(-w)).item(), rel=1e-5)


def test_padded_chunk_steps_are_left_out_of_the_action_side():
    _, gf = make_pair(resample_directions=False)
    batch = make_pi_batch()
    w_full = gf.forward(batch)[1]["gateflow/wasserstein"]
    padded = dict(batch, action_is_pad=torch.zeros_like(batch["action_is_pad"]))
    padded["action_is_pad"][:, 2:] = True
    w_padded = gf.forward(padded)[1]["gateflow/wasserstein"]
    changed = dict(padded, action=padded["action"].clone())
    changed["action"][:, 2:] += 10.0  # values behind the padding do not reach W
    assert w_padded != w_full
    assert w_padded == pytest.approx(gf.forward(changed)[1]["gateflow/wasserstein"], rel=1e-6)


def test_refinement_changes_actions_once_e_is_non_zero_and_kv_reuse_changes_nothing():
    base, gf = make_pair()
    activate_enhancement(gf)
    batch = make_pi_batch()
    refined = chunk(gf, batch)
    assert len(gf.model.refinement_telemetry) == 2
    assert not torch.allclose(refined, chunk(base, batch), atol=1e-4)
    gf.config.refinement_iterations = 0  # a_0 only: PI05's actions
    assert torch.equal(chunk(gf, batch), chunk(base, batch))
    gf.config.refinement_iterations = 2
    gf.config.refinement_kv_reuse = False  # recompute the whole prefix per refinement
    torch.testing.assert_close(chunk(gf, batch), refined, rtol=0, atol=1e-6)
    gf.config.refinement_kv_reuse, gf.config.refinement_noise = True, "fresh"
    assert not torch.allclose(chunk(gf, batch), refined, atol=1e-4)


def test_gate_layer_selects_where_h_is_taken():
    batch = make_pi_batch()
    values = {}
    for layer in (0, 1, -1):
        _, gf = make_pair(gate_layer=layer)
        activate_enhancement(gf)
        values[layer] = loss(gf, batch)
    assert torch.equal(values[1], values[-1])  # -1 = the last of the 2 tiny layers
    assert not torch.equal(values[0], values[1])
    message = r"`--policy.gate_layer \(for 'gemma_tiny', 2 layers\)` must be an integer in \[-2, 1\]. Got 2"
    with pytest.raises(ConfigError, match=message):
        make_pi_config("gf_vla", gate_layer=2)


def test_warmup_counts_optimizer_steps():
    torch.manual_seed(0)
    gf = GFVLAPolicy(make_pi_config("gf_vla", refinement_warmup_steps=10))
    batch = make_pi_batch()
    gammas = []
    for _ in range(3):
        gammas.append(gf.forward(batch)[1]["gateflow/gamma"])
        gf.update()  # what lerobot-train calls after optimizer.step()
    assert gammas == pytest.approx([0.0, 0.04, 0.08])
    assert int(gf.model.train_steps) == 3
    gf.eval()
    assert gf.model.gamma == 0.4  # inference uses the full strength


def test_save_load_round_trip(tmp_path):
    _, gf = make_pair(resample_directions=False)
    activate_enhancement(gf)
    gf.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").read_text().count('"type": "gf_vla"') == 1
    assert set(load_file(tmp_path / "model.safetensors")) == set(gf.state_dict())
    loaded = GFVLAPolicy.from_pretrained(tmp_path)
    assert isinstance(loaded.config, GFVLAConfig) and loaded.config.transport_dim == gf.config.transport_dim
    for name, tensor in gf.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    batch = make_pi_batch()
    assert torch.equal(chunk(loaded, batch), chunk(gf, batch))


def test_pi05_checkpoint_loads_into_gf_vla_and_logs_the_new_keys(tmp_path, caplog):
    base, _ = make_pair()
    base.save_pretrained(tmp_path)
    with caplog.at_level(logging.INFO):
        gf = GFVLAPolicy.from_pretrained(tmp_path, config=make_pi_config("gf_vla"))
    message = next(r.getMessage() for r in caplog.records if "new to the checkpoint" in r.getMessage())
    assert message.startswith(f"Initialized {len(GATEFLOW_KEYS)} tensors")
    assert all(key in message for key in GATEFLOW_KEYS)
    batch = make_pi_batch()
    assert torch.equal(chunk(gf, batch), chunk(base, batch))  # it acts exactly like the pi0.5 it came from


def replace_weights(folder, tensors: dict) -> None:
    """`tensors` as `folder`'s model.safetensors, as a checkpoint written elsewhere (or by 0.1.0) holds them: no
    card of ours records the sha256 of other weights (that case: tests/test_reliability.py)."""
    save_file(tensors, folder / "model.safetensors")
    (folder / "README.md").unlink(missing_ok=True)


def test_checkpoints_that_do_not_match_raise(tmp_path):
    base, _ = make_pair()
    base.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    replace_weights(tmp_path, {**weights, "model.extra.weight": torch.zeros(2)})
    with pytest.raises(ValueError, match=r"1 unexpected keys \['model.extra.weight'\]"):
        GFVLAPolicy.from_pretrained(tmp_path, config=make_pi_config("gf_vla"))
    del weights["model.action_out_proj.bias"]
    replace_weights(tmp_path, weights)
    with pytest.raises(ValueError, match=r"1 missing keys \['model.action_out_proj.bias'\]"):
        VLAExtPI05Policy.from_pretrained(tmp_path)


def test_a_gf_vla_checkpoint_missing_its_gate_is_refused_not_reinitialized(tmp_path):
    """Only a start from a base type may add GateFlow's tensors; a gf_vla checkpoint without them (10 missing)
    used to evaluate with a fresh gate and one INFO line."""
    _, gf = make_pair()
    gf.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    replace_weights(tmp_path, {k: v for k, v in weights.items() if not k.startswith("model.gateflow.")})
    with pytest.raises(ValueError, match=r"does not match `gf_vla`.*9 missing keys \['model.gateflow."):
        GFVLAPolicy.from_pretrained(tmp_path)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(gate_mode="soft"), r"`--policy.gate_mode` must be one of \['fixed', 'off', 'random', 'tr.*Got 'soft'"),
        (dict(action_pooling="max"), r"`--policy.action_pooling` must be one of"),
        (dict(refinement_noise="new"), r"`--policy.refinement_noise` must be one of \['fresh', 'same'\]"),
        (dict(temperature=0.0), r"`--policy.temperature` must be a finite number > 0. Got 0.0"),
        (dict(refinement_iterations=-1), r"`--policy.refinement_iterations` must be an integer >= 0"),
        (dict(paligemma_variant="gemma_7b"), r"`--policy.paligemma_variant` must be one of .*Got 'gemma_7b'"),
        (dict(action_expert_size="gemma_small_expert"), r"must share depth"),
        (dict(vision_variant="siglip_huge"), r"`--policy.vision_variant` must be one of"),
        (dict(image_resolution=(32, 48)), r"`--policy.image_resolution` must be square"),
        (dict(n_action_steps=PI_CHUNK + 1), r"`--policy.n_action_steps` \(6\) cannot be greater than `--policy.ch"),
        (dict(optimizer_grad_clip_norm=float("nan")), r"`--policy.optimizer_grad_clip_norm \(0 = no clipping\)`"),
        (dict(text_tokenizer_name="lerobot_vla_ext/words"), r"`--policy.text_tokenizer_name` must be one of \['lerob"),
        (
            dict(tokenizer_name="lerobot_vla_ext/byte-tokenizer", text_tokenizer_name="x/y"),
            r"--policy.tokenizer_name=lerobot_vla_ext/byte-tokenizer and --policy.text_tokenizer_name=x/y name two",
        ),
    ],
)
def test_bad_config_values_name_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        make_pi_config("gf_vla", **overrides)


def deterministic_weights(policy) -> None:
    """Every parameter from a generator seeded by its name (vision-tower names as transformers >= 5.6 spells
    them): the same weights whatever order or scheme the library initializes with."""
    with torch.no_grad():
        for name, parameter in policy.named_parameters():
            key = name.replace("vision_tower.vision_model.", "vision_tower.")
            generator = torch.Generator().manual_seed(zlib.crc32(key.encode()))
            parameter.copy_(0.05 * torch.randn(parameter.shape, generator=generator).to(parameter.dtype))


def test_pinned_loss():
    """Regression pin of GF-VLA's computation, loss and sampled chunk, on weights that do not depend on how the
    library initializes. These numbers were measured equal to the last digit on LeRobot 0.6.1 (transformers 5.5.4,
    our 0.1.0) and LeRobot 0.7.1 (transformers 5.22.2, our 0.2.0). The earlier pins, 2.140991 / 2.148657, were
    of the freshly initialized model: transformers 5.22 initializes 52 of the tiny PaliGemma's tensors otherwise
    (its language model, projector and lm_head), which alone moves them to 2.595732 / 2.593131; with 0.6.1's
    initial weights loaded, 0.7.1 gives 2.140991 again (docs/lerobot_0_7.md)."""
    values = {}
    for norm in ("none", "input_norm"):
        _, gf = make_pair(gate_input_norm=norm)
        deterministic_weights(gf)
        values[norm] = loss(gf, make_pi_batch()).item()
        values[f"{norm} chunk sum"] = chunk(gf, make_pi_batch()).double().sum().item()
    assert values["none"] == pytest.approx(1.977793, rel=1e-5), values
    assert values["input_norm"] == pytest.approx(1.977863, rel=1e-5), values
    assert values["none chunk sum"] == pytest.approx(1.952954, rel=1e-4), values
    assert values["input_norm chunk sum"] == pytest.approx(1.944816, rel=1e-4), values


def test_input_norm_and_rms_readings_differ_once_the_norm_weights_are_learned():
    """`gate_input_norm`: "input_norm" is the gated layer's own RMSNorm, x / rms(x) * (1 + w) (Gemma's), "rms"
    drops the learned scale. Fresh tiny weights have w = 0, where the two agree (so a pin on them cannot tell
    them apart); with learned weights they differ, and so does the gate."""
    _, gf = make_pair(gate_input_norm="input_norm")
    model = gf.model
    layer = model.paligemma_with_expert.paligemma.model.language_model.layers[gf.config.resolved_gate_layer]
    width = layer.input_layernorm.weight.shape[0]
    hidden = torch.randn(2, 5, width, generator=torch.Generator().manual_seed(3))
    rms = hidden * torch.rsqrt(hidden.square().mean(-1, keepdim=True) + 1e-6)
    torch.testing.assert_close(model._gate_input(hidden), rms, rtol=1e-5, atol=1e-6)
    learned = torch.linspace(-0.5, 2.0, width)
    with torch.no_grad():
        layer.input_layernorm.weight.copy_(learned)
    torch.testing.assert_close(model._gate_input(hidden), rms * (1 + learned), rtol=1e-5, atol=1e-6)
    transport = {}
    for norm in ("input_norm", "rms"):
        gf.config.gate_input_norm = norm
        gf.train()
        torch.manual_seed(7)
        _, info = gf.forward(make_pi_batch())
        transport[norm] = info["gateflow/wasserstein"]
    torch.testing.assert_close(model._gate_input(hidden), rms, rtol=1e-5, atol=1e-6)  # "rms" ignores w
    assert abs(transport["input_norm"] - transport["rms"]) > 1e-3 * abs(transport["rms"]), transport


def test_gradient_checkpointing_gives_the_same_gradients():
    """The checkpointed joint pass is recomputed in backward with the same GateFlow draws."""
    grads = []
    for checkpointing in (False, True):
        _, gf = make_pair(gradient_checkpointing=checkpointing, gate_mode="random")
        activate_enhancement(gf)
        loss(gf, make_pi_batch()).backward()
        grads.append({n: p.grad.clone() for n, p in gf.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name, grad in grads[0].items():
        torch.testing.assert_close(grads[1][name], grad, rtol=1e-5, atol=1e-7, msg=name)


def test_bfloat16_model_trains_and_samples():
    torch.manual_seed(0)
    gf = GFVLAPolicy(make_pi_config("gf_vla", dtype=torch.bfloat16))
    activate_enhancement(gf)
    batch = make_pi_batch()
    value = loss(gf, batch)
    value.backward()
    assert torch.isfinite(value) and gf.model.gateflow.p_obs.weight.grad is not None
    assert torch.isfinite(chunk(gf, batch)).all()


def test_a_gamma_far_above_the_papers_is_named_once(caplog):
    with caplog.at_level(logging.WARNING):
        make_pi_config("gf_vla", gamma=1e9)
        make_pi_config("gf_vla", gamma=0.4)
    assert caplog.text.count("--policy.gamma=1000000000.0 is above 1") == 1 and "gamma=0.4" not in caplog.text


def test_0_1_0s_tokenizer_name_is_read_as_lerobots_text_tokenizer_name(caplog):
    """LeRobot 0.7's pi0 / pi0.5 have `text_tokenizer_name`; our 0.1.0 called it `tokenizer_name`. An old value
    is moved there with a warning (the saved config has the LeRobot field only); two names are refused above."""
    with caplog.at_level(logging.WARNING):
        config = make_pi_config("gf_vla", text_tokenizer_name=PALIGEMMA, tokenizer_name=BYTE)
    assert (config.text_tokenizer_name, config.tokenizer_name) == ("lerobot_vla_ext/byte-tokenizer", None)
    assert "read as LeRobot's --policy.text_tokenizer_name" in caplog.text
    assert GFVLAPolicy(config).model.paligemma_with_expert.paligemma.config.text_config.vocab_size == 260


def test_table_4s_ema_is_lerobots_and_the_retired_policy_field_names_its_replacement():
    """EMA 0.999 is LeRobot's `--ema` (test_configs: the paper config sets it); 0.1.0's `--policy.ema_decay` is
    refused with the flags that replace it, and the policy has no EMA of its own to swap in at eval."""
    with pytest.raises(ConfigError, match=r"--policy.ema_decay=0.999 is retired.*--ema.type=constant --ema.decay="):
        make_pi_config("gf_vla", ema_decay=0.999)
    _, gf = make_pair()
    before = {k: v.clone() for k, v in gf.state_dict().items()}
    gf.train()
    gf.update()
    gf.eval()
    after = gf.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k != "model.warmup.steps")
    assert int(after["model.warmup.steps"]) == int(before["model.warmup.steps"]) + 1


def test_a_0_1_0_checkpoint_with_its_own_ema_loads_without_it(tmp_path, caplog):
    """0.1.0 saved its weight EMA under `model.ema.`; 0.2.0 skips those tensors, saying so, and loads the rest."""
    _, gf = make_pair()
    gf.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    ema = {"model.ema.updates": torch.tensor(3), "model.ema.avg__action_out_proj__weight": torch.zeros(2, 2)}
    replace_weights(tmp_path, {**weights, **ema})
    with caplog.at_level(logging.WARNING):
        loaded = GFVLAPolicy.from_pretrained(tmp_path)
    assert "2 tensors of an earlier lerobot_policy_vla_ext are not read" in caplog.text and "--ema.type" in caplog.text
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in gf.state_dict().items())


def test_each_refinement_gates_with_the_previous_prediction(monkeypatch):
    """Algorithm 2: refinement n's pseudo-target is a_{n-1} (padded dims zeroed), not a_0 and not noise."""
    import lerobot_policy_vla_ext.gf_vla.modeling_gf_vla as modeling

    _, gf = make_pair()
    activate_enhancement(gf)
    predictions, targets = [], []
    real_integrate, real_gate = modeling.euler_integrate, gf.model._gate

    def integrate(*args, **kwargs):
        predictions.append(real_integrate(*args, **kwargs))
        return predictions[-1]

    def gate(hidden, actions, *args):
        targets.append(actions)
        return real_gate(hidden, actions, *args)

    monkeypatch.setattr(modeling, "euler_integrate", integrate)
    monkeypatch.setattr(gf.model, "_gate", gate)
    chunk(gf, make_pi_batch())
    assert len(predictions) == 3 and len(targets) == 2  # a_0, a_1, a_2 and two gated passes
    for n, target in enumerate(targets):
        torch.testing.assert_close(target, gf.model._pseudo_target(predictions[n]))
    assert not torch.allclose(targets[1], targets[0])  # a_1 differs from a_0 once E is non-zero


def test_the_random_gate_is_uniform_on_0_1_and_is_the_gate_applied(monkeypatch):
    from scipy.stats import kstest

    _, gf = make_pair(gate_mode="random")
    activate_enhancement(gf)
    gates = torch.stack([gf.model.gateflow.draw_random_gate(1) for _ in range(2000)]).flatten()
    assert kstest(gates.numpy(), "uniform").pvalue > 0.01 and 0 <= gates.min() and gates.max() <= 1
    batch, outputs = make_pi_batch(), {}
    for value in (0.25, 0.75):  # the drawn g is the one applied and logged
        monkeypatch.setattr(gf.model.gateflow, "draw_random_gate", lambda *a, value=value, **k: torch.tensor(value))
        torch.manual_seed(5)
        gf.train()
        outputs[value] = gf.forward(batch)
    assert outputs[0.25][1]["gateflow/gate_mean"] == 0.25 and outputs[0.75][1]["gateflow/gate_mean"] == 0.75
    assert outputs[0.25][0].item() != outputs[0.75][0].item()


def test_the_literal_refinement_warmup_gates_with_the_models_own_prediction_after_the_warmup(monkeypatch):
    """`refinement_warmup_mode=refinement`: full gamma, A* before `refinement_warmup_steps`, the model's own
    a_0 (no gradient) after them."""
    _, gf = make_pair(refinement_warmup_mode="refinement", refinement_warmup_steps=3)
    targets = []
    real_context = gf.model.gate_context

    def context(actions, mask):
        targets.append(actions)
        return real_context(actions, mask)

    monkeypatch.setattr(gf.model, "gate_context", context)
    batch = make_pi_batch()
    for steps in (0, 3):
        gf.model.train_steps.fill_(steps)
        assert loss_dict(gf, batch)["gateflow/gamma"] == pytest.approx(0.4)  # no gamma ramp in this reading
    torch.testing.assert_close(targets[0], gf.prepare_action(batch))  # A* during the warmup
    assert not torch.allclose(targets[1], gf.prepare_action(batch)) and not targets[1].requires_grad
    assert (targets[1][..., PI_ACTION:] == 0).all()  # a pseudo-target: padded action dims zeroed like A*'s


def loss_dict(policy, batch) -> dict:
    policy.train()
    return policy.forward(batch)[1]


def test_from_start_time_is_euler_from_s_to_0_at_the_full_step_size():
    """The warm-start refinement's integration: LeRobot's euler_integrate (t from 1 to 0) on the re-timed field
    is forward Euler from t = s to 0 with round(s * N) steps of size s / k."""
    from lerobot.policies.common.flow_matching import euler_integrate

    from lerobot_vla_ext.methods.gateflow import from_start_time, renoise, start_steps

    velocity = lambda x, t: x * t[:, None] + 1.0  # noqa: E731  (depends on t: a wrong clock shows)
    s, total = 0.4, 10
    k = start_steps(s, total)
    x_s = renoise(torch.full((2, 3), 2.0), torch.zeros(2, 3), s)  # (1 - s) * actions with zero noise
    expected = x_s.clone()
    for i in range(k):
        t = torch.full((2,), s - i * s / k)
        expected = expected - s / k * velocity(expected, t)
    torch.testing.assert_close(euler_integrate(from_start_time(velocity, s), x_s, k), expected)
    assert (k, start_steps(1.0, total), start_steps(0.01, total)) == (4, 10, 1)


def test_warm_start_refinement_renoises_the_previous_prediction_and_runs_fewer_steps(monkeypatch):
    import lerobot_policy_vla_ext.gf_vla.modeling_gf_vla as modeling

    _, gf = make_pair(refinement_start_time=0.5, num_inference_steps=4)
    activate_enhancement(gf)
    calls, real_integrate = [], modeling.euler_integrate

    def integrate(velocity, x_1, num_steps, **kwargs):
        calls.append((x_1, num_steps, real_integrate(velocity, x_1, num_steps, **kwargs)))
        return calls[-1][2]

    monkeypatch.setattr(modeling, "euler_integrate", integrate)
    batch = make_pi_batch()
    warm = chunk(gf, batch)
    noise = calls[0][0]
    assert [steps for _, steps, _ in calls] == [4, 2, 2]  # a_0 in 4 steps, each refinement from t = 0.5 in 2
    for n in (1, 2):  # refinement n starts from a_{n-1} re-noised to t = 0.5 (the same noise as a_0)
        torch.testing.assert_close(calls[n][0], 0.5 * noise + 0.5 * calls[n - 1][2])
    gf.config.refinement_start_time = 1.0  # the paper's: every refinement from noise
    calls.clear()
    assert not torch.allclose(chunk(gf, batch), warm) and [steps for _, steps, _ in calls] == [4, 4, 4]
    assert all(torch.equal(x_1, noise) for x_1, _, _ in calls)
    with pytest.raises(ConfigError, match="refinement_start_time"):
        make_pi_config("gf_vla", refinement_start_time=0.0)
