"""SWOL on pi0 / pi0.5: hooks, the auxiliary pass, the loss and its masks, inference equality, loading."""

import logging

import lerobot_policy_vla_ext  # noqa: F401  (registers the policy types)
import pytest
import torch
from conftest import PI_CHUNK, make_pi_batch, make_pi_config
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.factory import get_policy_class
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from safetensors.torch import load_file

from lerobot_vla_ext.backbones.tokenizers import make_byte_tokenizer
from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.methods.swol import FUTURE, Predictor, capture_stream, resolve_layers, swol_loss
from lerobot_vla_ext.transforms.swol import SWOLFuturePromptStep, SWOLSplitFutureStep

BASES = ["pi0", "pi05"]
IMAGE = "observation.images.front"


def make_pair(base: str, seed: int = 0, **swol_overrides):
    """A tiny base (vla_ext_<base>) and its SWOL type holding the same base weights."""
    torch.manual_seed(seed)
    plain = get_policy_class(f"vla_ext_{base}")(make_pi_config(f"vla_ext_{base}"))
    swol = get_policy_class(f"swol_{base}")(make_pi_config(f"swol_{base}", **swol_overrides))
    missing, unexpected = swol.load_state_dict(plain.state_dict(), strict=False)
    assert all(key.startswith("model.swol_predictor.") for key in missing) and missing and not unexpected
    return plain, swol


def training_batch(seed: int = 0, future_pad=(False, True, False)) -> dict:
    """make_pi_batch plus the frame at t + c (as SWOLSplitFutureStep leaves it) and LeRobot's pad flags."""
    batch = make_pi_batch(seed=seed)
    generator = torch.Generator().manual_seed(seed + 1)
    batch[FUTURE + IMAGE] = torch.rand(batch[IMAGE].shape, generator=generator)
    batch[FUTURE + OBS_STATE] = batch[OBS_STATE] + 0.1
    flags = torch.tensor([[False, pad] for pad in future_pad])
    batch[f"{IMAGE}_is_pad"], batch[f"{OBS_STATE}_is_pad"] = flags, flags.clone()
    return batch


def language_model(policy):
    return policy.model.paligemma_with_expert.paligemma.model.language_model


def prefix(policy, batch):
    images, img_masks = policy._preprocess_images(batch)
    embs, pad, att = policy.model.embed_prefix(
        images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
    )
    mask_4d, position_ids = prefix_attention(pad, att)
    return embs, pad, mask_4d, position_ids


@pytest.mark.parametrize("base", BASES)
def test_hooks_return_the_layer_they_claim(base):
    """Layer l = output of block l: checked against transformers' hidden_states and an explicit loop, in the
    prefix-only pass and in the joint training pass."""
    _, policy = make_pair(base)
    policy.eval()
    batch = training_batch()
    lm = language_model(policy)
    depth = len(lm.layers)
    with torch.no_grad():
        embs, pad, mask_4d, position_ids = prefix(policy, batch)
        reference = lm(inputs_embeds=embs, attention_mask=mask_4d, position_ids=position_ids, output_hidden_states=True)
        for layer in range(depth + 1):
            explicit = run_vlm_layers(lm, embs, 0, layer, mask_4d, position_ids)
            with capture_stream(lm, layer) as captured:
                run_vlm_layers(lm, embs, 0, depth, mask_4d, position_ids)
                lm.norm(explicit)  # layer L's capture point is the final norm's input
            assert torch.equal(captured[0], explicit)
            if layer < depth:  # transformers' last entry is after the final norm
                torch.testing.assert_close(captured[0], reference.hidden_states[layer], rtol=1e-5, atol=1e-6)
        # the joint (prefix + suffix) training pass sees the same prefix stream (at real tokens: a pad token's
        # own row is fully masked, and the two passes fill such rows differently)
        policy.train()
        for layer in (1, depth):
            with capture_stream(lm, layer) as captured:
                torch.manual_seed(0)
                get_policy_class(f"vla_ext_{base}").forward(policy, batch)
            explicit = run_vlm_layers(lm, embs, 0, layer, mask_4d, position_ids)
            torch.testing.assert_close(captured[0][pad], explicit[pad], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("mode, target", [("swol", 1), ("swol", 2), ("dwm", 1), ("dwmd", 2)])
def test_auxiliary_pass_stops_at_the_target_layer_without_grad(base, mode, target):
    _, policy = make_pair(base, swol_mode=mode) if mode != "swol" else make_pair(base)
    if mode == "swol":
        policy.config.swol_target_layer = target
    calls, grad_enabled = [], []

    def count(module, args, output):
        calls.append(module)
        grad_enabled.append(torch.is_grad_enabled())

    hooks = [layer.register_forward_hook(count) for layer in language_model(policy).layers]
    policy.train()
    loss, _ = policy.forward(training_batch())
    for hook in hooks:
        hook.remove()
    # The joint pass runs LeRobot's compute_layer_complete (no layer-module calls): every call is the aux pass.
    assert len(calls) == target and not any(grad_enabled)
    loss.backward()
    assert policy.model.swol_predictor.net[0].weight.grad.abs().sum() > 0


def test_eq_4_masks_and_stop_gradient():
    torch.manual_seed(0)
    prediction = torch.randn(3, 4, 5, requires_grad=True)
    target = torch.randn(3, 4, 5, requires_grad=True)
    tokens = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]], dtype=torch.bool)
    samples = torch.tensor([True, True, False])
    per_sample, mean = swol_loss(prediction, target, tokens, samples)
    expected0 = (prediction[0, :2] - target[0, :2]).square().sum(-1).mean()
    torch.testing.assert_close(per_sample[0], expected0)
    assert per_sample[2] == 0 and mean.item() == pytest.approx(per_sample[:2].mean().item())
    mean.backward()
    assert target.grad is None and prediction.grad[2].abs().sum() == 0 and prediction.grad[0, 2:].abs().sum() == 0
    none_kept = swol_loss(prediction, target, tokens, torch.zeros(3, dtype=torch.bool))[1]
    assert none_kept == 0 and none_kept.requires_grad


@pytest.mark.parametrize("base", BASES)
def test_future_padding_and_weight(base):
    plain, policy = make_pair(base)
    for p in (plain, policy):
        p.train()
    batch = training_batch(future_pad=(False, True, False))
    torch.manual_seed(5)
    per_sample, output = policy.forward(batch, reduction="none")
    torch.manual_seed(5)
    base_per_sample, _ = plain.forward(batch, reduction="none")
    swol_part = (per_sample - base_per_sample) / policy.config.swol_weight
    assert swol_part[1].abs() < 1e-3 and (swol_part[[0, 2]] > 0).all()  # sample 1's t + c is past the episode
    assert output["swol_samples"] == 2 and output["swol_loss"] == pytest.approx(
        swol_part[[0, 2]].mean().item(), rel=1e-2
    )
    # the padded sample's future frame does not reach the loss
    changed = dict(batch, **{FUTURE + IMAGE: batch[FUTURE + IMAGE].clone()})
    changed[FUTURE + IMAGE][1] = 0.0
    torch.manual_seed(5)
    assert policy.forward(changed)[1]["swol_loss"] == pytest.approx(output["swol_loss"], rel=1e-6)
    # weight 0: exactly the base's loss
    policy.config.swol_weight = 0.0
    torch.manual_seed(5)
    loss, output = policy.forward(batch)
    torch.manual_seed(5)
    assert torch.equal(loss, plain.forward(batch, reduction="none")[0].mean()) and output["swol_loss"] > 0


@pytest.mark.parametrize("base", BASES)
def test_inference_is_the_base_policys_bit_for_bit(base):
    plain, policy = make_pair(base)
    batch = make_pi_batch()
    for p in (plain, policy):
        p.eval()
        p.reset()
    noise = torch.randn(3, PI_CHUNK, plain.config.max_action_dim)
    called = []
    hook = policy.model.swol_predictor.register_forward_hook(lambda *args: called.append(1))
    assert torch.equal(policy.predict_action_chunk(batch, noise=noise), plain.predict_action_chunk(batch, noise=noise))
    for _ in range(PI_CHUNK + 1):
        torch.manual_seed(1)
        expected = plain.select_action(batch)
        torch.manual_seed(1)
        assert torch.equal(policy.select_action(batch), expected)
    hook.remove()
    assert not called  # the predictor is not in the inference path


@pytest.mark.parametrize("base", BASES)
def test_save_load_and_start_from_the_base(base, tmp_path, caplog):
    plain, policy = make_pair(base, swol_predictor="transformer", swol_predictor_heads=4)
    policy.save_pretrained(tmp_path / "swol")
    assert any(k.startswith("model.swol_predictor.") for k in load_file(tmp_path / "swol" / "model.safetensors"))
    loaded = get_policy_class(f"swol_{base}").from_pretrained(tmp_path / "swol")
    assert loaded.config.type == f"swol_{base}" and loaded.config.swol_predictor == "transformer"
    for name, tensor in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    plain.save_pretrained(tmp_path / "base")
    with caplog.at_level(logging.INFO):
        get_policy_class(f"swol_{base}").from_pretrained(tmp_path / "base", config=make_pi_config(f"swol_{base}"))
    assert any("new to the checkpoint: model.swol_predictor." in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("kind", ["mlp", "linear", "transformer"])
def test_predictor_kinds(kind):
    predictor = Predictor(16, kind, num_heads=4)
    out = predictor(torch.randn(2, 5, 16), torch.ones(2, 5, dtype=torch.bool))
    assert out.shape == (2, 5, 16)
    if kind == "mlp":
        assert [type(m).__name__ for m in predictor.net] == ["Linear", "GELU", "Linear"]


def test_split_step_and_future_prompt():
    split = SWOLSplitFutureStep(feature_ndims={IMAGE: 3, OBS_STATE: 1})
    states = torch.tensor([[[0.0, 0.5], [0.9, -0.9]], [[0.2, 0.1], [0.2, 0.1]]])  # (B, t / t + c, S)
    two = {IMAGE: torch.rand(2, 2, 3, 8, 8), OBS_STATE: states}
    out = split({TransitionKey.OBSERVATION: two})[TransitionKey.OBSERVATION]
    assert torch.equal(out[IMAGE], two[IMAGE][:, 0]) and torch.equal(out[FUTURE + IMAGE], two[IMAGE][:, 1])
    one = {IMAGE: torch.rand(2, 3, 8, 8), OBS_STATE: torch.zeros(2, 2)}
    assert split({TransitionKey.OBSERVATION: one})[TransitionKey.OBSERVATION].keys() == one.keys()  # inference
    with pytest.raises(ValueError, match=r"must hold 2 frames"):
        split({TransitionKey.OBSERVATION: {OBS_STATE: torch.zeros(2, 3, 2)}})
    prompt = SWOLFuturePromptStep(tokenizer_name="lerobot_vla_ext/byte-tokenizer", max_length=64, max_state_dim=2)
    transition = {TransitionKey.OBSERVATION: out, TransitionKey.COMPLEMENTARY_DATA: {"task": ["reach", "reach"]}}
    future = prompt(transition)[TransitionKey.OBSERVATION]
    texts = [make_byte_tokenizer().decode(t, skip_special_tokens=True) for t in future[FUTURE + OBS_LANGUAGE_TOKENS]]
    assert texts[0] == "Task: reach, State: 243 12;\nAction: " and texts[1] == "Task: reach, State: 153 140;\nAction: "


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(swol_mode="jepa"), r"`--policy.swol_mode` must be one of \['dwm', 'dwmd', 'swol'\]. Got 'jepa'"),
        (dict(swol_target_layer=9), r"`--policy.swol_target_layer .*` must be an integer in \[-3, 2\]. Got 9"),
        (dict(swol_predictor="rnn"), r"`--policy.swol_predictor` must be one of"),
        (dict(swol_weight=-1.0), r"`--policy.swol_weight` must be a finite number >= 0"),
        (dict(swol_future_offset=0), r"`--policy.swol_future_offset \(or null\)` must be an integer >= 1"),
        (dict(swol_tokens="text"), r"`--policy.swol_tokens` must be one of"),
    ],
)
def test_bad_swol_values_name_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        make_pi_config("swol_pi0", **overrides)


def test_defaults_are_the_papers_and_delta_indices():
    config = make_pi_config("swol_pi05")
    assert config.observation_delta_indices == [0, PI_CHUNK]
    from lerobot_policy_vla_ext.swol.configuration_swol_pi0 import SWOLPI0Config

    defaults = SWOLPI0Config()
    assert (defaults.swol_weight, defaults.swol_target_layer, defaults.swol_predictor) == (1e-4, 9, "mlp")
    assert defaults.swol_layers == (18, 9) and defaults.paligemma_variant == "gemma_2b"
    assert make_pi_config("swol_pi0", swol_mode="dwmd").swol_layers == (2, 2)


@pytest.mark.parametrize("base", BASES)
def test_gradient_checkpointing_gives_the_same_loss_and_gradients(base):
    results = []
    for checkpointing in (False, True):
        _, policy = make_pair(base, gradient_checkpointing=checkpointing)
        policy.train()
        torch.manual_seed(3)
        loss, output = policy.forward(training_batch())
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        results.append((loss.detach(), output["swol_loss"], grads))
    (loss0, swol0, grads0), (loss1, swol1, grads1) = results
    torch.testing.assert_close(loss1, loss0)
    assert swol1 == pytest.approx(swol0)
    assert grads0.keys() == grads1.keys() and any(k.startswith("model.swol_predictor") for k in grads0)
    for name, grad in grads0.items():
        torch.testing.assert_close(grads1[name], grad, rtol=1e-4, atol=1e-6, msg=name)


@pytest.mark.parametrize("base", BASES)
def test_bfloat16_base_trains_with_swol(base):
    torch.manual_seed(0)
    policy = get_policy_class(f"swol_{base}")(make_pi_config(f"swol_{base}", dtype=torch.bfloat16))
    policy.train()
    loss, output = policy.forward(training_batch())
    loss.backward()
    assert torch.isfinite(loss) and output["swol_loss"] > 0
    assert policy.model.swol_predictor.net[0].weight.grad is not None


def test_dwm_fixes_only_its_input_layer_unless_asked():
    """The paper fixes DWM's input (layer 1) only; its target is SWOL's unless `swol_dwm_target=input`."""
    assert resolve_layers("dwm", -1, 9, 18) == (1, 9)
    assert resolve_layers("dwm", -1, 9, 18, dwm_target="input") == (1, 1)
    assert resolve_layers("dwmd", -1, 9, 18) == (18, 18) and resolve_layers("swol", -1, 9, 18) == (18, 9)


def _swol_gradients(policy, batch, weight: float) -> dict[str, torch.Tensor]:
    """Gradients of the training loss with `swol_weight` = weight, per VLM block (summed |grad|)."""
    policy.config.swol_weight = weight
    policy.train()
    policy.zero_grad()
    torch.manual_seed(0)
    policy.forward(batch)[0].backward()
    blocks = language_model(policy).layers
    grads = {f"block {i + 1}": sum(p.grad.abs().sum() for p in b.parameters() if p.grad is not None)
             for i, b in enumerate(blocks)}  # fmt: skip
    grads["embeddings"] = policy.model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight.grad
    return grads


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize(("mode", "reached", "untouched"), [("swol", [1, 2], []), ("dwm", [1], [2])])
def test_the_swol_gradient_reaches_the_layers_below_its_input_and_no_others(base, mode, reached, untouched):
    """L_SWOL's gradient flows into every block up to its input layer (SWOL: L = 2, all of them; DWM: layer 1,
    so block 2 gets none of it) and into the image projection: the loss shapes the representations."""
    _, policy = make_pair(base, swol_mode=mode)
    batch = training_batch()
    base_only, with_swol = _swol_gradients(policy, batch, 0.0), _swol_gradients(policy, batch, 1.0)
    for block in reached:
        assert not torch.allclose(with_swol[f"block {block}"], base_only[f"block {block}"]), (mode, block)
    for block in untouched:
        torch.testing.assert_close(with_swol[f"block {block}"], base_only[f"block {block}"])
    assert not torch.allclose(with_swol["embeddings"], base_only["embeddings"])


@pytest.mark.parametrize("base", BASES)
def test_the_target_comes_from_the_frame_at_t_plus_c(base):
    """Changing only the future frame changes L_SWOL; changing only a padded sample's future frame (t + c
    past its episode end) does not."""
    _, policy = make_pair(base)
    policy.train()

    def swol_loss_of(batch):
        torch.manual_seed(0)
        return policy.forward(batch)[1]["swol_loss"]

    batch = training_batch(future_pad=(False, True, False))
    reference = swol_loss_of(batch)
    other_future = dict(batch)
    other_future[FUTURE + IMAGE] = batch[FUTURE + IMAGE].flip(-1)  # same current frame, another future
    assert swol_loss_of(other_future) != pytest.approx(reference)
    padded_only = dict(batch)
    padded_only[FUTURE + IMAGE] = batch[FUTURE + IMAGE].clone()
    padded_only[FUTURE + IMAGE][1] = 1.0 - padded_only[FUTURE + IMAGE][1]  # sample 1's t + c is padding
    assert swol_loss_of(padded_only) == pytest.approx(reference, rel=1e-6)
