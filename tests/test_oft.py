"""`vla_ext_oft` and `swol_oft`: parallel decoding under both attention readings, LoRA on the backbones, the paper's
defaults, bit-exact save / load, hub-shaped backbones that a checkpoint no longer needs, SWOL's perception tokens
and inference as its base, and the real CLIs."""

from __future__ import annotations

import json
import shutil

import lerobot_policy_vla_ext  # noqa: F401  (registers the policy types)
import pytest
import torch
from conftest import BIN, MW_TASK, eval_metaworld_cli, run_cli
from hub_fixtures import dinov2_with_registers, llama, siglip
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_policy_vla_ext import SWOLOFTConfig, VLAExtOFTConfig, VLAExtOFTPolicy

from lerobot_vla_ext.checks import ConfigError

CHUNK = 3
# Two LM layers: in one layer every empty action slot gets the same update (zero queries attend uniformly),
# so the slots differ only from the second layer on, through their positions. The towers have one layer, so
# their patch features are the last layer's (OFT's -2 would be the embeddings).
TINY = dict(vision_backbones=("dinov2_tiny", "siglip_vision_tiny"), language_model="llama_mini",
            tokenizer_name="lerobot_vla_ext/byte-tokenizer", tokenizer_max_length=48, vision_image_size=None,
            vision_feature_layer=-1,
            chunk_size=CHUNK, n_action_steps=CHUNK, lora_rank=4, device="cpu", push_to_hub=False)  # fmt: skip
TINY_FLAGS = [
    "--policy.vision_backbones=[dinov2_tiny,siglip_vision_tiny]", "--policy.language_model=llama_mini",
    "--policy.tokenizer_name=lerobot_vla_ext/byte-tokenizer", "--policy.vision_image_size=null",
    "--policy.vision_feature_layer=-1",
    f"--policy.chunk_size={CHUNK}", f"--policy.n_action_steps={CHUNK}", "--policy.lora_rank=4", "--policy.device=cpu",
    "--policy.push_to_hub=false",
]  # fmt: skip


def _policy(meta, cls=VLAExtOFTConfig, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    return make_policy(cls(**{**TINY, **overrides}), ds_meta=meta)


def _batch(policy, dataset, count: int = 4, with_action: bool = True) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = LeRobotDataset(dataset.repo_id, root=dataset.root,
                            delta_timestamps=resolve_delta_timestamps(policy.config, dataset.meta))  # fmt: skip
    raw = torch.utils.data.default_collate([frames[i] for i in range(count)])
    if not with_action:
        raw = {key: value for key, value in raw.items() if not key.startswith("action")}
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    return pre(raw)


def test_defaults_are_table_6_and_the_oft_code_bases():
    config = VLAExtOFTConfig()
    assert (config.lora_rank, config.lora_scale_alpha, config.lora_dropout) == (32, 16, 0.0)
    assert (config.optimizer_lr, config.chunk_size, config.n_action_steps) == (5e-4, 10, 10)
    assert (config.vision_image_size, config.use_proprio) == (224, False)
    assert config.attention_mode == "bidirectional" and config.vision_feature_layer == -2
    assert config.language_model == "meta-llama/Llama-2-7b-hf"
    assert config.get_optimizer_preset().grad_clip_norm == float("inf")  # OFT does not clip
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    scheduler = config.get_scheduler_preset().build(optimizer, 200_000)
    assert [scheduler.lr_lambdas[0](step) for step in (0, 99_999, 100_000)] == [1.0, 1.0, 0.1]


def test_trains_only_the_adapters_and_new_heads_and_loads_bit_exact(metaworld_dataset, tmp_path):
    policy = _policy(metaworld_dataset.meta)
    trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in name or not name.startswith(("model.language_model.", "model.visual.encoders."))
                             for name in trainable)  # fmt: skip
    assert any(name.startswith("model.visual.encoders.0.") and "lora_" in name for name in trainable)  # DINOv2
    assert not any(".model.head." in name for name in trainable)  # SigLIP's pooling head is never used
    assert any(name.startswith("model.visual.mlp.") for name in trainable)  # the new projector trains in full
    frozen = policy.model.language_model.layers[0].mlp.up_proj.base_layer.weight
    assert not frozen.requires_grad
    batch = _batch(policy, metaworld_dataset)
    policy.train()
    loss, info = policy.forward(batch)
    per_sample, _ = policy.forward(batch, reduction="none")
    with torch.no_grad():  # OFT's L1 over every element of the real steps, from the chunk the model predicts
        predicted = policy.predict_action_chunk({k: v for k, v in batch.items() if not k.startswith("action")})
    policy.train()
    real = ~batch["action_is_pad"]
    assert real.all()  # the first frames of their episodes: no padding here (test_oft_loss_masks_padded_steps)
    assert loss.item() == pytest.approx((predicted - batch["action"]).abs().mean().item(), rel=1e-5)
    assert per_sample.shape == (4,)
    torch.testing.assert_close(per_sample, (predicted - batch["action"]).abs().mean(dim=(1, 2)), rtol=1e-5, atol=1e-6)
    loss.backward()
    assert all(p.grad is not None for p in policy.parameters() if p.requires_grad)
    assert frozen.grad is None
    full = _policy(metaworld_dataset.meta, lora_rank=0)  # everything trains but what no loss reaches (the towers'
    unread = {id(p) for encoder in full.model.visual.encoders for p in encoder.unread_parameters()}  # unread parts)
    assert unread and all(p.requires_grad == (id(p) not in unread) for p in full.parameters())
    assert not any("lora_" in n for n, _ in full.named_parameters())

    observation = _batch(policy, metaworld_dataset, with_action=False)
    chunk = policy.predict_action_chunk(observation)
    assert chunk.shape == (4, CHUNK, 4) and not torch.allclose(chunk[:, 0], chunk[:, 1])
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = VLAExtOFTPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(loaded.predict_action_chunk(observation), chunk)
    policy.reset()
    actions = [policy.select_action(observation) for _ in range(CHUNK)]
    assert torch.equal(torch.stack(actions, dim=1), chunk)


@pytest.mark.parametrize("mode, sees_the_tail", [("bidirectional", True), ("causal_prefix", False)])
def test_attention_modes(metaworld_dataset, mode, sees_the_tail):
    """Bidirectional: the perception tokens see the proprio token after them; causal_prefix: they do not, and
    each sees only the tokens before it. The action slots see everything in both."""
    policy = _policy(metaworld_dataset.meta, attention_mode=mode, use_proprio=True, sequence_layout="slots")
    batch = _batch(policy, metaworld_dataset, count=2, with_action=False)
    model, lm = policy.model, policy.model.language_model
    from lerobot_vla_ext.backbones.vlm_layers import run_vlm_layers

    def streams(state):
        images = [batch[key] for key in policy.config.image_features]
        tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
        sequence = model.embed(images, tokens, mask, state)  # the proprio token after the perception tokens
        with torch.no_grad():
            hidden = run_vlm_layers(lm, sequence.embeddings, 0, len(lm.layers), sequence.mask_4d, sequence.positions)
        return hidden, sequence.perception

    (before, perception), (after, _) = streams(batch["observation.state"]), streams(batch["observation.state"] + 1)
    changed = ~torch.isclose(before[:, :perception], after[:, :perception]).all(dim=-1)
    assert changed.any().item() == sees_the_tail
    assert not torch.allclose(before[:, -1], after[:, -1])  # the last action slot sees the proprio token


def test_a_checkpoint_saved_before_the_layout_field_keeps_the_layout_it_was_trained_in(metaworld_dataset, tmp_path):
    policy = _policy(metaworld_dataset.meta, sequence_layout="slots")
    policy.save_pretrained(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    del config["sequence_layout"]  # as 0.2.0-dev wrote it
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    loaded = VLAExtOFTPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.sequence_layout == "slots"
    observation = _batch(policy, metaworld_dataset, with_action=False)
    policy.eval()
    assert torch.equal(loaded.predict_action_chunk(observation), policy.predict_action_chunk(observation))


def test_ofts_layout_and_the_hidden_states_its_head_reads(metaworld_dataset):
    """sequence_layout "oft": [BOS, patches, proprio, the prompt's other tokens, slots, EOS], and the head reads the
    position before each slot (the last real prompt token for the first); "slots" reads the slots' own."""
    from lerobot_vla_ext.backbones.vlm_layers import run_vlm_layers

    policy = _policy(metaworld_dataset.meta, use_proprio=True, tokenizer_max_length=96)  # a right-padded prompt
    assert policy.config.sequence_layout == "oft"
    batch = _batch(policy, metaworld_dataset, count=2, with_action=False)
    model, lm = policy.model, policy.model.language_model
    images = [batch[key] for key in policy.config.image_features]
    tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    state = batch["observation.state"]
    sequence = model.embed(images, tokens, mask, state)
    patches, prompt, slots = 16 * len(images), tokens.shape[1], model.num_slots
    embed = lm.get_input_embeddings()
    with torch.no_grad():
        assert torch.equal(sequence.embeddings[:, 0], embed(tokens[:, 0]))  # BOS first
        assert torch.equal(sequence.embeddings[:, 1 + patches], model.proprio(state))  # right after the patches
        assert torch.equal(sequence.embeddings[:, 2 + patches : 1 + patches + prompt], embed(tokens[:, 1:]))
        assert sequence.slot_start == 1 + patches + prompt
        assert sequence.perception == sequence.slot_start  # SWOL's Z_P: every token before the slots, proprio too
        assert sequence.embeddings.shape[1] == sequence.slot_start + slots + 1
        assert torch.equal(sequence.embeddings[:, -1], embed(torch.full_like(tokens[:, 0], model.eos_token_id)))
        real = mask.sum(dim=1)  # right-padded: BOS and real - 1 prompt tokens after the patches and the proprio
        assert (real < prompt).all()
        expected = torch.stack([torch.cat([(patches + r).view(1), sequence.slot_start + torch.arange(slots - 1)])
                                for r in real])  # fmt: skip
        assert torch.equal(model.head_positions(sequence), expected)
        hidden = lm.norm(run_vlm_layers(lm, sequence.embeddings, 0, len(lm.layers), sequence.mask_4d,
                                        sequence.positions))  # fmt: skip
        by_hand = model.action_head(torch.stack([hidden[i, expected[i]] for i in range(len(real))]))
        torch.testing.assert_close(model(images, tokens, mask, state), by_hand)
        own = model.action_head(hidden[:, sequence.slot_start : sequence.slot_start + slots])
        assert not torch.allclose(by_hand, own)  # the two readings differ on the same pass
        model.config.sequence_layout = "slots"
        slots_sequence = model.embed(images, tokens, mask, state)
        assert torch.equal(model.head_positions(slots_sequence)[0], slots_sequence.slot_start + torch.arange(slots))
        assert slots_sequence.perception == slots_sequence.slot_start - 1  # the proprio after the perception tokens


def test_normalized_actions_and_state_are_clipped_to_ofts_bounds(metaworld_dataset):
    from lerobot_policy_vla_ext.oft.processor_vla_ext_oft import ClipNormalizedProcessorStep

    stats = {key: dict(value) for key, value in metaworld_dataset.meta.stats.items()}
    for key in ("action", "observation.state"):  # narrow the quantiles so that some values fall beyond them
        middle = (torch.as_tensor(stats[key]["q01"]) + torch.as_tensor(stats[key]["q99"])) / 2
        stats[key] = {**stats[key], "q01": middle - 0.01, "q99": middle + 0.01}
    for clip in (True, False):
        config = VLAExtOFTConfig(**TINY, use_proprio=True, clip_normalized=clip)
        make_policy(config, ds_meta=metaworld_dataset.meta)  # the features
        pre, _ = make_pre_post_processors(config, dataset_stats=stats)
        assert any(isinstance(step, ClipNormalizedProcessorStep) for step in pre.steps) == clip
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        deltas = {"action": [i / metaworld_dataset.fps for i in range(CHUNK)]}
        frames = LeRobotDataset(metaworld_dataset.repo_id, root=metaworld_dataset.root, delta_timestamps=deltas)
        batch = pre(torch.utils.data.default_collate([frames[i] for i in range(4)]))
        for key in ("action", "observation.state"):
            peak = batch[key].abs().max().item()
            assert (peak == 1.0) if clip else (peak > 1.0), (key, peak)


def test_bad_settings_name_the_field():
    for overrides, message in [
        (dict(lora_rank=-1), "--policy.lora_rank"), (dict(attention_mode="causal"), "--policy.attention_mode"),
        (dict(prompt_template="do it"), "--policy.prompt_template"), (dict(n_action_steps=20), "n_action_steps"),
        (dict(language_model="gpt"), "--policy.language_model"), (dict(lora_dropout=1.0), "--policy.lora_dropout"),
    ]:  # fmt: skip
        with pytest.raises(ConfigError, match=message):
            VLAExtOFTConfig(**{**TINY, **overrides})
    with pytest.raises(ConfigError, match="--policy.swol_target_layer .for .llama_mini., 2 layers"):
        SWOLOFTConfig(**TINY, swol_target_layer=9)


def test_hub_shaped_backbones_give_their_weights_and_a_checkpoint_builds_without_them(metaworld_dataset, tmp_path):
    """OFT's backbones from hub-shaped folders (DINOv2 with registers, the dual SiglipModel, LlamaForCausalLM):
    the LoRA-wrapped layers hold the folders' weights; the checkpoint loads after the folders are gone."""
    from transformers import AutoModel, LlamaForCausalLM

    root = tmp_path / "hub"
    folders = [dinov2_with_registers(root / "dinov2"), siglip(root / "siglip"), llama(root / "llama")]
    policy = _policy(metaworld_dataset.meta, vision_backbones=(str(folders[0]), str(folders[1])),
                     language_model=str(folders[2]), tokenizer_name=str(folders[2]), vision_image_size=224)  # fmt: skip
    reference = LlamaForCausalLM.from_pretrained(folders[2]).model.layers[0].self_attn.q_proj.weight
    assert torch.equal(policy.model.language_model.layers[0].self_attn.q_proj.base_layer.weight, reference)
    dino = AutoModel.from_pretrained(folders[0]).encoder.layer[0].attention.q_proj.weight
    ours = policy.model.visual.encoders[0].model.encoder.layer[0].attention.q_proj.base_layer.weight
    assert torch.equal(ours, dino)
    assert set(policy._fsdp_wrap_modules) <= {type(module).__name__ for module in policy.modules()}
    observation = _batch(policy, metaworld_dataset, count=2, with_action=False)
    chunk = policy.predict_action_chunk(observation)
    policy.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())["backbone_configs"]
    assert set(saved) == {str(folder) for folder in folders}
    for folder in folders[:2]:  # the tokenizer (the LM's folder) stays: the processor loads it by name
        shutil.rmtree(folder)
    assert torch.equal(VLAExtOFTPolicy.from_pretrained(tmp_path / "ckpt").predict_action_chunk(observation), chunk)


# --- SWOL on OFT ---------------------------------------------------------------------------------------------
def _swol_pair(meta):
    plain = _policy(meta)
    swol = _policy(meta, cls=SWOLOFTConfig, swol_target_layer=1)
    missing, unexpected = swol.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(key.startswith("model.swol_predictor.") for key in missing) and not unexpected
    return plain, swol


def test_swol_target_is_ofts_own_pass_at_t_plus_c_cut_to_the_perception_tokens(metaworld_dataset):
    """With the frame at t + c set to the frame at t, Z^l_P' equals the main pass's stream at layer l on the
    perception tokens (which, under bidirectional attention, also saw the empty action slots)."""
    from lerobot_vla_ext.methods.swol import FUTURE, capture_stream, split_future

    _, swol = _swol_pair(metaworld_dataset.meta)
    batch = _batch(swol, metaworld_dataset)
    assert any(key.startswith(FUTURE) for key in batch)
    current = {key: batch[key] for key in split_future(batch)}
    lm = swol.model.language_model
    with torch.no_grad(), capture_stream(lm, 1) as captured:
        VLAExtOFTPolicy.forward(swol, batch)
    target, pad, images = swol._auxiliary_pass(batch, current, 1)
    prompt, patches = batch["observation.language.tokens"].shape[1], 16 * len(swol.config.image_features)
    assert images == slice(1, 1 + patches) and pad.shape[1] == patches + prompt  # [BOS, patches, the prompt's rest]
    torch.testing.assert_close(target[pad], captured[0][:, : pad.shape[1]][pad], rtol=1e-5, atol=1e-5)


def test_oft_loss_masks_padded_steps(metaworld_dataset):
    """Padded chunk steps (past an episode's end) add nothing to the loss: changing their targets changes
    nothing, changing a real step's target does; the mean is over the real steps only."""
    policy = _policy(metaworld_dataset.meta)
    policy.eval()  # no dropout: the same prediction on each call
    batch = _batch(policy, metaworld_dataset)
    pad = torch.zeros_like(batch["action_is_pad"])
    pad[:, 1:] = True  # every step after the first padded (CHUNK = 3)
    batch = {**batch, "action_is_pad": pad}
    with torch.no_grad():
        loss, _ = policy.forward(batch)
        predicted = policy.predict_action_chunk({k: v for k, v in batch.items() if not k.startswith("action")})
        error = (predicted - batch["action"])[:, :1]  # the real step only
        moved = batch["action"].clone()
        moved[pad] += 100.0
        assert policy.forward({**batch, "action": moved})[0].item() == pytest.approx(loss.item(), rel=1e-6)
        moved = batch["action"].clone()
        moved[:, 0] += 100.0  # |e - 100| = 100 - e for every |e| < 100
        assert policy.forward({**batch, "action": moved})[0].item() == pytest.approx(100 - error.mean().item())
    expected = error.abs().mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_swol_oft_trains_with_both_terms_and_infers_as_its_base(metaworld_dataset):
    plain, swol = _swol_pair(metaworld_dataset.meta)
    assert swol.model.swol_predictor.net[0].in_features == swol.model.language_model.config.hidden_size
    batch = _batch(swol, metaworld_dataset)
    swol.train()
    loss, info = swol.forward(batch)
    assert info["swol_loss"] > 0 and info["swol_samples"] > 0
    plain.eval()
    swol.eval()  # the base term is the plain OFT's own loss on the same weights and frames (no dropout)
    with torch.no_grad():
        loss, info = swol.forward(batch)
        base, _ = plain.forward({k: v for k, v in batch.items() if k in _batch(plain, metaworld_dataset)})
    assert loss.item() == pytest.approx(base.item() + swol.config.swol_weight * info["swol_loss"], rel=1e-5)
    swol.train()
    loss, info = swol.forward(batch)
    loss.backward()
    assert swol.model.swol_predictor.net[0].weight.grad.abs().sum() > 0
    observation = _batch(plain, metaworld_dataset, with_action=False)
    assert torch.equal(swol.predict_action_chunk(observation), plain.predict_action_chunk(observation))


def _train_flags(dataset, output_dir, steps: int = 3) -> list[str]:
    return ["--dataset.repo_id=local/metaworld", f"--dataset.root={dataset.root}", "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}", "--env_eval_freq=0", f"--steps={steps}", "--batch_size=2", "--num_workers=0",
            f"--save_freq={steps}", "--log_freq=1", "--trackio.enable=false", f"--output_dir={output_dir}"]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", ["vla_ext_oft", "swol_oft"])
def test_train_then_eval_through_the_real_clis(metaworld_dataset, tmp_path, policy_type):
    """Train and evaluate; from the trained base, `lerobot-vla-convert` writes a swol_oft checkpoint that trains."""
    swol = ["--policy.swol_target_layer=1"]
    command = [
        str(BIN / "lerobot-train"),
        f"--policy.type={policy_type}",
        *TINY_FLAGS,
        *(swol if policy_type == "swol_oft" else []),
        *_train_flags(metaworld_dataset, tmp_path / "train"),
    ]
    output = run_cli(command, cwd=tmp_path)
    assert "l1_loss:" in output and ("swol_loss:" in output) == (policy_type == "swol_oft")
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["type"] == policy_type
    train_config = json.loads((checkpoint / "train_config.json").read_text())
    assert train_config["optimizer"]["grad_clip_norm"] == float("inf")
    info, _ = eval_metaworld_cli(checkpoint, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2
    if policy_type == "vla_ext_oft":
        converted = tmp_path / "swol_init"
        run_cli([str(BIN / "lerobot-vla-convert"), "--policy.type=swol_oft", *TINY_FLAGS, *swol,
                 f"--policy.pretrained_path={checkpoint}", *_train_flags(metaworld_dataset, tmp_path / "unused"),
                 f"--convert_to={converted}"], cwd=tmp_path)  # fmt: skip
        trained = run_cli([str(BIN / "lerobot-train"), f"--policy.path={converted}",
                           *_train_flags(metaworld_dataset, tmp_path / "swol", steps=1)], cwd=tmp_path)  # fmt: skip
        assert "swol_loss:" in trained


def test_a_lora_rank_above_the_narrowest_adapted_width_is_refused(metaworld_dataset):
    """--policy.lora_rank=100000 used to die in the allocator; now one line names the flag and the bound."""
    with pytest.raises(ConfigError, match=r"--policy.lora_rank=100000 exceeds the narrowest adapted layer's width"):
        _policy(metaworld_dataset.meta, lora_rank=100000)


# --- from OpenVLA-7B ------------------------------------------------------------------------------------------
OPENVLA_SIZES = dict(tokenizer_max_length=48, chunk_size=CHUNK, n_action_steps=CHUNK, lora_rank=0, device="cpu",
                     push_to_hub=False)  # fmt: skip


def _openvla_policy(meta, folder, **overrides):
    """vla_ext_oft from an OpenVLA folder, at the paper's towers and image size (the folder's tiny widths)."""
    torch.manual_seed(0)
    config = VLAExtOFTConfig(openvla_path=str(folder), **{"tokenizer_name": str(folder), **OPENVLA_SIZES, **overrides})
    return make_policy(config, ds_meta=meta)


@pytest.fixture(scope="module")
def openvla(tmp_path_factory):
    from hub_fixtures import openvla_checkpoint

    return openvla_checkpoint(tmp_path_factory.mktemp("openvla") / "openvla-7b")


def test_an_openvla_checkpoint_loads_by_name_and_computes_what_openvlas_towers_and_projector_do(
    openvla, metaworld_dataset
):
    """OpenVLA's own towers (timm) on the same pixels: their second-to-last block's patch tokens are ours, and
    the projector of both concatenated is ours; the LM's weights are the checkpoint's. Its remote code never ran."""
    import sys

    folder, reference = openvla
    policy = _openvla_policy(metaworld_dataset.meta, folder)
    assert not [name for name in sys.modules if "prismatic" in name]
    images = torch.rand(2, 3, 224, 224)
    encoders, ours = policy.model.visual.encoders, []
    with torch.no_grad():
        features = []
        for encoder, (name, tower), (mean, std) in zip(encoders, reference["towers"].items(),
                                                       [((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
                                                        ((0.5,) * 3, (0.5,) * 3)], strict=True):  # fmt: skip
            pixels = (images - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
            timm_patches = tower.get_intermediate_layers(pixels, n={len(tower.blocks) - 2})[0]  # OpenVLA's forward
            ours.append(encoder(images).flatten(1, 2))
            torch.testing.assert_close(ours[-1], timm_patches, rtol=1e-4, atol=1e-4, msg=name)
            features.append(timm_patches)
        projector = reference["projector"]
        fused = torch.cat(features, dim=-1)
        expected = projector.fc3(
            torch.nn.functional.gelu(projector.fc2(torch.nn.functional.gelu(projector.fc1(fused))))
        )
        torch.testing.assert_close(policy.model.visual(images).flatten(1, 2), expected, rtol=1e-4, atol=1e-4)
    from safetensors import safe_open

    name = "language_model.model.layers.1.mlp.down_proj.weight"
    shard = json.loads((folder / "model.safetensors.index.json").read_text())["weight_map"][name]
    with safe_open(str(folder / shard), "pt") as weights:
        ours = policy.model.state_dict()["language_model.layers.1.mlp.down_proj.weight"]
        assert ours.dtype == torch.float32 and torch.equal(ours, weights.get_tensor(name).float())
    assert policy.config.backbone_configs["google/siglip-so400m-patch14-224"]["hidden_act"] == "gelu"  # timm's


def test_a_saved_checkpoint_from_openvla_no_longer_needs_it_and_bad_folders_are_refused(
    openvla, metaworld_dataset, tmp_path
):
    folder, _ = openvla
    policy = _openvla_policy(metaworld_dataset.meta, folder)
    policy.save_pretrained(tmp_path / "ckpt")
    moved = tmp_path / "openvla-moved"
    folder.rename(moved)  # the checkpoint holds every weight and the backbone configs
    try:
        loaded = VLAExtOFTPolicy.from_pretrained(tmp_path / "ckpt")
        state, reloaded = policy.state_dict(), loaded.state_dict()
        assert all(torch.equal(state[k], reloaded[k]) for k in state)
        with pytest.raises(ConfigError, match="`--policy.openvla_path` .* no such folder here"):
            _openvla_policy(metaworld_dataset.meta, folder, tokenizer_name=TINY["tokenizer_name"])
    finally:
        moved.rename(folder)
    broken = tmp_path / "not-openvla"
    shutil.copytree(folder, broken)
    (broken / "config.json").write_text(
        json.dumps({**json.loads((folder / "config.json").read_text()), "model_type": "llama"})
    )
    with pytest.raises(ConfigError, match="config.json model_type 'llama', not 'openvla'"):
        _openvla_policy(metaworld_dataset.meta, broken)
    with pytest.raises(ConfigError, match="needs `--policy.vision_backbones`"):
        VLAExtOFTConfig(openvla_path=str(folder), vision_backbones=("dinov2_tiny",))
    from safetensors.torch import save_file

    (broken / "config.json").write_text((folder / "config.json").read_text())
    save_file({"language_model.model.mystery.weight": torch.zeros(2)}, str(broken / "model-extra.safetensors"))
    index = json.loads((broken / "model.safetensors.index.json").read_text())
    index["weight_map"]["language_model.model.mystery.weight"] = "model-extra.safetensors"
    (broken / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(ConfigError, match=r"does not load into vla_ext_oft by name: not placed: \['language_model"):
        _openvla_policy(metaworld_dataset.meta, broken)  # strictly by name: nothing is dropped unannounced


def test_the_prompt_ends_in_the_empty_token_oft_reads_the_first_action_from(tmp_path, metaworld_dataset):
    """OFT trains on "...\\nOut: " + actions, so Llama's tokenizer writes the empty "\u2581" token (Llama-2's 29871)
    after the colon, and the first action is read there; 0.2.0's template stopped at the colon."""
    from lerobot_policy_vla_ext.oft.configuration_vla_ext_oft import OPENVLA_PROMPT
    from transformers import AutoTokenizer

    folder = llama(tmp_path / "llama")
    tokenizer = AutoTokenizer.from_pretrained(folder)
    earlier = "In: What action should the robot take to {task}?\nOut:"
    ends = {}
    for template in (OPENVLA_PROMPT, earlier):
        policy = _policy(metaworld_dataset.meta, tokenizer_name=str(folder), prompt_template=template,
                         tokenizer_max_length=128)  # one token per character here
        batch = _batch(policy, metaworld_dataset, count=1, with_action=False)
        tokens, mask = batch["observation.language.tokens"][0], batch["observation.language.attention_mask"][0]
        ends[template] = tokenizer.convert_ids_to_tokens(tokens[mask.bool()].tolist()[-2:])
    assert ends[OPENVLA_PROMPT] == [":", "\u2581"] and ends[earlier][-1] == ":"


@pytest.mark.parametrize("targets", ["backbones", "all_linear"])
def test_lora_targets_the_projector_as_ofts_all_linear_or_trains_it_in_full(targets, metaworld_dataset):
    """OFT's finetune.py puts LoRA on every linear layer of the VLA, OpenVLA-7B's trained projector included
    ("all_linear", the paper configs); "backbones" trains the projector in full (new beside separate backbones).
    The proprio projector and the action head train in full either way."""
    policy = _policy(metaworld_dataset.meta, lora_targets=targets)
    trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
    projector = {name for name in trainable if name.startswith("model.visual.mlp.")}
    if targets == "all_linear":
        assert projector and all("lora_" in name for name in projector)  # its own weights frozen
    else:
        assert projector and not any("lora_" in name for name in projector)
    assert any(name.startswith("model.action_head.") and "lora_" not in name for name in trainable)
    from lerobot_vla_ext.tools.train_configs import config_path

    paper = json.loads(config_path("vla_ext_oft_paper.json").read_text())["policy"]
    assert paper["lora_targets"] == "all_linear"


def test_a_chunk_past_its_episodes_end_is_left_out_of_the_loss_as_oft_drops_it(metaworld_dataset):
    policy = _policy(metaworld_dataset.meta, drop_incomplete_chunks=True)
    batch = _batch(policy, metaworld_dataset)
    batch["action_is_pad"] = batch["action_is_pad"].clone()
    batch["action_is_pad"][0, -1] = True  # sample 0's chunk runs past its episode's end
    policy.train()
    torch.manual_seed(0)
    dropped, _ = policy.forward(batch)
    rest = {key: value[1:] for key, value in batch.items() if isinstance(value, torch.Tensor)}
    torch.manual_seed(0)
    kept, _ = policy.forward(rest)
    torch.testing.assert_close(dropped, kept, rtol=1e-5, atol=1e-6)
    policy.config.drop_incomplete_chunks = False  # LeRobot's reading: its real steps count
    assert not torch.allclose(policy.forward(batch)[0], kept, rtol=1e-5, atol=1e-6)


def test_the_inference_centre_crop_is_ofts_and_only_at_inference(metaworld_dataset):
    from lerobot_policy_vla_ext.oft.modeling_vla_ext_oft import center_crop_resized

    images = torch.rand(2, 3, 8, 8)
    torch.testing.assert_close(center_crop_resized(images, 1.0), images)
    cropped = center_crop_resized(images, 0.5)  # the centre 4 x 4, resized back to 8 x 8
    torch.testing.assert_close(cropped, torch.nn.functional.interpolate(images[..., 2:6, 2:6], size=(8, 8),
                                                                         mode="bilinear", antialias=True))  # fmt: skip
    plain, cropping = (_policy(metaworld_dataset.meta, inference_center_crop=side) for side in (None, 0.949))
    observation = _batch(plain, metaworld_dataset, with_action=False)
    assert not torch.allclose(plain.predict_action_chunk(observation), cropping.predict_action_chunk(observation))
    batch = _batch(plain, metaworld_dataset)
    plain.train(), cropping.train()
    assert torch.equal(plain.forward(batch)[0], cropping.forward(batch)[0])  # training sees LeRobot's transforms


def test_ofts_gripper_stays_in_the_datas_units_and_constant_dimensions_become_zero(metaworld_dataset, tmp_path):
    """OFT's normalization mask leaves the gripper unnormalized and sets dimensions the data holds constant to 0;
    the postprocessor returns the gripper the model predicts as it is, and the saved processors keep the stats."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import PolicyProcessorPipeline

    stats = {key: dict(value) for key, value in metaworld_dataset.meta.stats.items()}
    stats["action"] = {**stats["action"], "q01": stats["action"]["q01"].copy(), "q99": stats["action"]["q99"].copy()}
    stats["action"]["q01"][1] = stats["action"]["q99"][1] = 0.25  # dimension 1 held constant
    policy = _policy(metaworld_dataset.meta, raw_action_dims=[-1], zero_constant_dims=True, clip_normalized=False)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    plain_pre, _ = make_pre_post_processors(_policy(metaworld_dataset.meta, clip_normalized=False).config,
                                            dataset_stats=stats)  # fmt: skip
    raw = torch.utils.data.default_collate([LeRobotDatasetFrames(metaworld_dataset)[i] for i in range(3)])
    ours, plain = pre(dict(raw))["action"], plain_pre(dict(raw))["action"]
    torch.testing.assert_close(ours[..., -1], raw["action"][..., -1])  # the gripper as the data has it
    assert (ours[..., 1] == 0).all() and not (plain[..., 1] == 0).all()  # the constant dimension
    torch.testing.assert_close(ours[..., [0, 2]], plain[..., [0, 2]])  # the others as LeRobot's normalizer
    predicted = torch.randn(3, CHUNK, 4)
    out = post(predicted.clone())
    torch.testing.assert_close(out[..., -1], predicted[..., -1], rtol=1e-5, atol=1e-5)  # the model's own gripper
    pre.save_pretrained(tmp_path / "pre")
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path / "pre", config_filename="policy_preprocessor.json")
    torch.testing.assert_close(loaded(dict(raw))["action"], ours)


def LeRobotDatasetFrames(dataset):  # noqa: N802  (a factory: the frames with the chunk's delta timestamps)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(dataset.repo_id, root=dataset.root,
                          delta_timestamps={"action": [i / dataset.fps for i in range(CHUNK)]})  # fmt: skip
