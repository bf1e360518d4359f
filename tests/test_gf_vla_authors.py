"""GF-VLA as the GateFlow authors' code computes the gate (Being-H's MPG) next to the paper's reading: where the
gate reads, what the action side is, where the stop-gradient acts, and gamma 0 = PI05 in every placement."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import PI_CHUNK, make_pi_batch, make_pi_config
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch
from lerobot_policy_vla_ext.gf_vla.modeling_gf_vla import GFVLAPolicy
from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy
from test_gf_vla import chunk, loss  # the same seeded training loss and refined chunk

from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.methods.gateflow import GateFlow

CONFIGS = Path(__file__).parents[1] / "configs"
AUTHORS = json.loads((CONFIGS / "gf_vla_authors_tiny_cpu.json").read_text())["policy"]
# The authors' reading but its fresh noise per refinement (which makes even a zero enhancement re-sample the chunk)
AUTHORS_FIELDS = {k: AUTHORS[k] for k in ("gate_placement", "gate_action_target", "gate_stop_gradient",
                                          "enhance_init", "enhance_layers", "transport_norm", "action_pooling",
                                          "gamma", "temperature", "refinement_iterations", "refinement_directions",
                                          "inference_gate_scope", "pseudo_target_padding", "gate_width",
                                          "transport_dim")}  # fmt: skip
# gamma 0 gives PI05 in each reading; the authors' round trip through the VLM width is no identity (tested below)
READINGS = {"paper": {}, "suffix": {"gate_placement": "suffix"},
            "authors": {k: v for k, v in AUTHORS_FIELDS.items() if k != "gate_width"}}  # fmt: skip


def pair(seed: int = 0, **overrides) -> tuple[VLAExtPI05Policy, GFVLAPolicy]:
    torch.manual_seed(seed)
    base = VLAExtPI05Policy(make_pi_config("vla_ext_pi05"))
    gf = GFVLAPolicy(make_pi_config("gf_vla", **overrides))
    missing, unexpected = gf.load_state_dict(base.state_dict(), strict=False)
    assert all(k.startswith(("model.gateflow.", "model.warmup.", "model.gate_up.", "model.gate_down."))
               for k in missing) and not unexpected  # fmt: skip
    gf.model.train_steps.fill_(10_000)  # past the warmup: full gamma
    return base, gf


def spy_gateflow(monkeypatch) -> list[dict]:
    calls = []
    forward = GateFlow.forward

    def recording(self, hidden, actions, *args, **kwargs):
        calls.append({"hidden": hidden.detach().clone(), "actions": actions.detach().clone()})
        return forward(self, hidden, actions, *args, **kwargs)

    monkeypatch.setattr(GateFlow, "forward", recording)
    return calls


def test_the_presets_set_the_authors_codes_values():
    gpu = json.loads((CONFIGS / "gf_vla_authors_reading.json").read_text())
    assert gpu["policy"]["pretrained_path"] == "lerobot/pi05_base" and gpu["ema"]["decay"] == 0.999
    for policy in (gpu["policy"], AUTHORS):
        assert (policy["gate_placement"], policy["gate_action_target"], policy["gate_stop_gradient"]) == (
            "suffix", "action_encoder", True)  # fmt: skip
        shape = (policy["enhance_init"], policy["enhance_layers"], policy["transport_norm"])
        assert shape == ("default", 1, "layer_norm")
        # lambda 0.1; tau 1.0 as both released training scripts and the docs pass it (the model config says 2.0)
        assert (policy["gamma"], policy["temperature"], policy["refinement_iterations"]) == (0.1, 1.0, 1)
        # lambda constant from step 0, new noise and new directions at every refinement / denoising step, one
        # observation at a time, the raw prediction encoded
        assert (policy["refinement_warmup_steps"], policy["refinement_noise"]) == (0, "fresh")
        assert (policy["refinement_directions"], policy["inference_gate_scope"]) == ("per_step", "sample")
        assert policy["pseudo_target_padding"] == "raw"
    # the gate in the VLM's width (the round trip up and back down), the transport space of that width
    assert gpu["policy"]["gate_width"] == AUTHORS["gate_width"] == "vlm"
    assert (gpu["policy"]["transport_dim"], AUTHORS["transport_dim"]) == (2048, 128)
    paper = make_pi_config("gf_vla")
    assert (paper.gate_placement, paper.gate_action_target, paper.gate_stop_gradient) == ("prefix", "actions", False)
    assert (paper.enhance_init, paper.enhance_layers, paper.transport_norm) == ("zero", 2, "none")


@pytest.mark.parametrize("reading", sorted(READINGS))
def test_gamma_0_is_pi05_bit_for_bit_in_every_placement(reading):
    """gamma 0 adds gamma * E(.) = 0 whatever E's initialization: PI05's loss and actions, refinements too."""
    base, gf = pair(**{**READINGS[reading], "gamma": 0.0})
    batch = make_pi_batch()
    assert torch.equal(loss(base, batch), loss(gf, batch))
    assert torch.equal(chunk(base, batch), chunk(gf, batch))
    assert len(gf.model.refinement_telemetry) == gf.config.refinement_iterations > 0


def test_the_gate_reads_the_tokens_its_placement_names(monkeypatch):
    """prefix: the prefix stream entering layer `gate_layer` (the VLM's width); suffix: the expert's input
    tokens, exactly PI05's `embed_suffix` of the pass (the expert's width)."""
    calls = spy_gateflow(monkeypatch)
    suffixes, prefixes = [], []
    embed_suffix, embed_prefix = PI05Pytorch.embed_suffix, PI05Pytorch.embed_prefix
    monkeypatch.setattr(PI05Pytorch, "embed_suffix", lambda self, *a: suffixes.append(embed_suffix(self, *a)) or
                        suffixes[-1])  # fmt: skip
    monkeypatch.setattr(PI05Pytorch, "embed_prefix", lambda self, *a: prefixes.append(embed_prefix(self, *a)) or
                        prefixes[-1])  # fmt: skip
    batch = make_pi_batch()

    _, gf = pair(gate_placement="suffix")
    loss(gf, batch)
    assert len(calls) == 1 and calls[0]["hidden"].shape[-1] == gf.config.expert_gemma.width
    assert torch.equal(calls[0]["hidden"], suffixes[-1][0].float())

    calls.clear()
    _, gf = pair(gate_placement="prefix", gate_layer=1)
    loss(gf, batch)
    embs, pad, att = prefixes[-1]
    mask_4d, positions = prefix_attention(pad, att)
    language_model = gf.model.paligemma_with_expert.paligemma.model.language_model
    with torch.no_grad():
        entering = run_vlm_layers(language_model, embs, 0, 1, mask_4d, positions, None)
    assert calls[0]["hidden"].shape[-1] == gf.config.vlm_gemma.width
    real = pad.bool()  # padded prompt tokens attend to nothing: their values are the kernels' business
    torch.testing.assert_close(calls[0]["hidden"][real], entering.float()[real], rtol=1e-5, atol=1e-5)


def test_the_action_encoder_target_is_the_models_own_encoder_of_the_clean_chunk(monkeypatch):
    calls = spy_gateflow(monkeypatch)
    batch = make_pi_batch()
    _, gf = pair(gate_action_target="action_encoder")
    loss(gf, batch)
    with torch.no_grad():
        expected = gf.model.action_in_proj(gf.prepare_action(batch))  # A*, normalized and padded, encoded
    assert torch.equal(calls[0]["actions"], expected.float())
    _, paper = pair()
    calls.clear()
    loss(paper, batch)
    assert torch.equal(calls[0]["actions"], paper.prepare_action(batch).float())  # the chunk itself


def test_the_stop_gradient_stops_the_gradient_through_the_gate_and_nowhere_else():
    """Same forward values either way, so the loss and E's gradient are the same; what differs is the
    gradient through W: P_act (reached only through W) gets none under the stop-gradient."""
    batch = make_pi_batch()
    grads = {}
    for stop in (False, True):
        _, gf = pair(**{**AUTHORS_FIELDS, "gate_stop_gradient": stop})
        value = loss(gf, batch)
        value.backward()
        gateflow = gf.model.gateflow
        grads[stop] = {"loss": value.detach(), "E": gateflow.enhance[0].weight.grad.clone(),
                       "P_obs": gateflow.p_obs.weight.grad.clone(), "P_act": gateflow.p_act.weight.grad}  # fmt: skip
    assert torch.equal(grads[True]["loss"], grads[False]["loss"])
    torch.testing.assert_close(grads[True]["E"], grads[False]["E"], rtol=1e-6, atol=1e-9)
    assert grads[True]["P_act"] is None or not grads[True]["P_act"].any()
    assert grads[False]["P_act"].abs().sum() > 0
    assert grads[True]["P_obs"].abs().sum() > 0  # through the enhancement E(P_obs(H) * g)
    assert not torch.allclose(grads[True]["P_obs"], grads[False]["P_obs"])  # less the path through W


def test_the_authors_reading_refines_on_the_suffix_over_the_base_prefix_cache(monkeypatch):
    """Each refinement gates every denoising step's suffix with a_{n-1}; the prefix is never gated."""
    calls = spy_gateflow(monkeypatch)
    base, gf = pair(**AUTHORS_FIELDS)
    batch = make_pi_batch()
    refined = chunk(gf, batch)
    steps, samples = gf.config.num_inference_steps, batch["action"].shape[0]  # each sample gated alone
    assert len(calls) == steps * gf.config.refinement_iterations * samples  # a_0 ungated, then refinement 1's steps
    assert all(c["hidden"].shape[:2] == (1, PI_CHUNK) for c in calls)  # one sample's chunk of action tokens
    assert not torch.allclose(refined, chunk(base, batch), atol=1e-4)  # E is not zero: the gate acts


@pytest.mark.slow
def test_the_authors_cpu_preset_trains_and_evaluates_through_lerobots_clis(metaworld_dataset, tmp_path):
    from conftest import BIN, eval_metaworld_cli, run_cli

    output = run_cli([str(BIN / "lerobot-train"), f"--config_path={CONFIGS / 'gf_vla_authors_tiny_cpu.json'}",
                      "--dataset.repo_id=local/metaworld", f"--dataset.root={metaworld_dataset.root}", "--steps=2",
                      "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1",
                      f"--output_dir={tmp_path / 'train'}"], cwd=tmp_path)  # fmt: skip
    assert "gateflow/wasserstein:" in output and "gateflow/gate_mean:" in output
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert {k: saved[k] for k in AUTHORS_FIELDS} == AUTHORS_FIELDS
    info, _ = eval_metaworld_cli(checkpoint, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2


def test_per_step_directions_are_drawn_at_every_denoising_step(monkeypatch):
    """The authors' MPG draws u_k at every call; under the suffix placement every denoising step of a
    refinement calls the gate, so per_step draws num_inference_steps sets per refinement, per_refinement one."""
    drawn, directions, draw = {}, [], GateFlow.draw_directions

    def recording(self, *args, **kwargs):
        directions.append(draw(self, *args, **kwargs))
        return directions[-1]

    monkeypatch.setattr(GateFlow, "draw_directions", recording)
    for mode in ("per_refinement", "per_step"):
        _, gf = pair(**{**AUTHORS_FIELDS, "refinement_directions": mode, "refinement_iterations": 2})
        directions.clear()
        chunk(gf, make_pi_batch())
        drawn[mode] = len({tuple(d.flatten()[:4].tolist()) for d in directions})
    steps = make_pi_config("gf_vla").num_inference_steps
    assert drawn == {"per_refinement": 2, "per_step": 2 * steps}


def test_per_step_directions_need_the_suffix_placement():
    with pytest.raises(ConfigError, match=r"refinement_directions=per_step.*gate_placement=suffix"):
        make_pi_config("gf_vla", refinement_directions="per_step")


@pytest.mark.parametrize("scope", ["sample", "batch"])
def test_with_a_per_sample_inference_gate_a_samples_chunk_does_not_depend_on_its_batch_mates(scope):
    """The authors run one observation at a time, so their batch-mean action side never mixes samples at
    inference; `inference_gate_scope="sample"` gates each sample alone (the same chunk as in a batch of one),
    "batch" pools the gate over the inference batch, as lerobot-eval batches envs."""
    _, gf = pair(**{**AUTHORS_FIELDS, "inference_gate_scope": scope, "refinement_noise": "same"})
    batch = make_pi_batch(batch_size=3)
    gf.eval()
    noise = torch.randn(3, PI_CHUNK, gf.config.max_action_dim, generator=torch.Generator().manual_seed(3))
    torch.manual_seed(7)
    together = gf.predict_action_chunk(batch, noise=noise)
    torch.manual_seed(7)
    alone = gf.predict_action_chunk({k: v[:1] for k, v in batch.items()}, noise=noise[:1])
    same = torch.allclose(together[:1], alone, rtol=0, atol=1e-6)
    assert same == (scope == "sample"), (together[:1] - alone).abs().max()


@pytest.mark.parametrize("padding", ["zero", "raw"])
def test_the_pseudo_target_is_zero_padded_or_the_raw_prediction(padding):
    _, gf = pair(pseudo_target_padding=padding)
    prediction = torch.randn(2, PI_CHUNK, gf.config.max_action_dim)
    target = gf.model._pseudo_target(prediction)
    action_dim = gf.config.output_features["action"].shape[0]
    assert torch.equal(target[..., :action_dim], prediction[..., :action_dim])
    assert torch.equal(target[..., action_dim:], prediction[..., action_dim:] if padding == "raw" else
                       torch.zeros_like(prediction[..., action_dim:]))  # fmt: skip


def test_the_authors_lambda_is_constant_from_the_first_step():
    _, gf = pair(**AUTHORS_FIELDS, refinement_warmup_steps=AUTHORS["refinement_warmup_steps"])
    gf.model.train_steps.fill_(0)
    gf.train()
    assert gf.model.gamma == AUTHORS["gamma"] == 0.1


def test_the_vlm_width_round_trip_projects_up_gates_and_projects_back_down(monkeypatch):
    """gate_width="vlm": the suffix tokens go up to the VLM width (Xavier weights, zero bias), GateFlow runs in
    that width, and H^ comes back down to the expert's width; a_0 is never gated, so never projected."""
    calls = spy_gateflow(monkeypatch)
    _, gf = pair(**AUTHORS_FIELDS)
    vlm, expert = gf.config.vlm_gemma.width, gf.config.expert_gemma.width
    assert (gf.model.gate_up.in_features, gf.model.gate_up.out_features) == (expert, vlm)
    assert (gf.model.gate_down.in_features, gf.model.gate_down.out_features) == (vlm, expert)
    assert not gf.model.gate_up.bias.any() and not gf.model.gate_down.bias.any()
    assert gf.model.gateflow.p_obs.in_features == vlm
    tokens = torch.randn(2, PI_CHUNK, expert)
    enhanced, _ = gf.model._gate(tokens, torch.randn(2, PI_CHUNK, gf.config.max_action_dim),
                                 torch.ones(2, PI_CHUNK, dtype=torch.bool), None, 0.0, gf.model._draws(2, "cpu"))
    up = gf.model.gate_up(tokens)
    assert calls[-1]["hidden"].shape[-1] == vlm and torch.allclose(calls[-1]["hidden"], up)
    torch.testing.assert_close(enhanced, gf.model.gate_down(up))  # gamma 0: down(up(H)), the round trip alone
    with pytest.raises(ConfigError, match=r"gate_width=vlm.*gate_placement=prefix"):
        make_pi_config("gf_vla", gate_width="vlm")
