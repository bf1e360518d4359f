"""MVP: shapes for several K, padding, the memory ring buffer vs recomputation, DDIM, CFG, SO(3), save/load."""

import lerobot_policy_vla_ext  # noqa: F401  (registers the policy types)
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import make_policy_config
from lerobot_policy_vla_ext.mvp.configuration_mvp import MVPConfig
from lerobot_policy_vla_ext.mvp.modeling_mvp import MVPPolicy
from lerobot_policy_vla_ext.mvp.processor_mvp import make_mvp_pre_post_processors

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.methods.dit import DiTActionHead
from lerobot_vla_ext.methods.memory import HistoryBuffer, history_indices, shorter_history

IMAGE, SIZE, ACTION_DIM, CHUNK, TOKENS = "observation.images.front", 32, 4, 4, 12
TINY_MVP = dict(
    vision_backbones=("dinov2_tiny", "siglip_vision_tiny"), language_model="llama_tiny", vision_image_size=None,
    tokenizer_name="lerobot_vla_ext/byte-tokenizer", tokenizer_max_length=TOKENS, pool_size=(2, 2), dit_width=32,
    dit_depth=1, dit_heads=4, chunk_size=CHUNK, n_action_steps=2, action_layout="xyz_gripper", device="cpu",
    repeated_diffusion_steps=2, num_inference_steps=3,
)  # fmt: skip


def make_config(history: int = 3, **overrides) -> MVPConfig:
    features = dict(
        input_features={IMAGE: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    return make_policy_config("mvp", **{**TINY_MVP, "history_length": history, **features, **overrides})


def make_policy(history: int = 3, seed: int = 0, **overrides) -> MVPPolicy:
    torch.manual_seed(seed)
    return MVPPolicy(make_config(history, **overrides))


def training_batch(history: int, batch: int = 2, seed: int = 0, pad_first: int = 1) -> dict:
    """LeRobot's format: K + 1 frames and K + N actions; the first `pad_first` history steps of sample 0
    are before its episode start."""
    generator = torch.Generator().manual_seed(seed)
    steps = history + 1
    images = (
        torch.rand(batch, steps, 3, SIZE, SIZE, generator=generator) if history else torch.rand(batch, 3, SIZE, SIZE)
    )
    pad = torch.zeros(batch, steps, dtype=torch.bool)
    pad[0, : min(pad_first, history)] = True
    action_pad = torch.zeros(batch, history + CHUNK, dtype=torch.bool)
    action_pad[:, :history] = pad[:, :history]
    out = {
        IMAGE: images,
        "action": torch.randn(batch, history + CHUNK, ACTION_DIM, generator=generator),
        "action_is_pad": action_pad,
        "observation.language.tokens": torch.randint(4, 260, (batch, TOKENS), generator=generator),
        "observation.language.attention_mask": torch.ones(batch, TOKENS, dtype=torch.bool),
    }
    if history:
        out[f"{IMAGE}_is_pad"] = pad
    return out


def current(batch: dict, history: int) -> dict:
    """The inference view of a training batch: the current frame only."""
    frame = batch[IMAGE][:, -1] if history else batch[IMAGE]
    return {IMAGE: frame, **{k: v for k, v in batch.items() if k.startswith("observation.language")}}


@pytest.mark.parametrize("history", [0, 1, 3])
def test_shapes_for_several_k(history):
    policy = make_policy(history)
    config = policy.config
    assert config.action_delta_indices == [*range(-history, 0), *range(CHUNK)]
    assert config.observation_delta_indices == ([*range(-history, 0), 0] if history else None)
    batch = training_batch(history)
    policy.train()
    loss, output = policy.forward(batch)
    per_sample, _ = policy.forward(batch, reduction="none")
    loss.backward()
    assert torch.isfinite(loss) and per_sample.shape == (2,)
    if history:  # past actions reach the loss through eq. 7's MLP
        assert policy.model.action_embed[0].weight.grad is not None
    policy.reset()
    assert policy.predict_action_chunk(current(batch, history)).shape == (2, CHUNK, ACTION_DIM)
    for _ in range(3):
        assert policy.select_action(current(batch, history)).shape == (2, ACTION_DIM)


def test_padded_history_has_no_effect():
    policy = make_policy(3).eval()
    batch = training_batch(3, pad_first=2)
    noisy = {k: v.clone() for k, v in batch.items()}
    noisy[IMAGE][0, :2] = torch.rand_like(noisy[IMAGE][0, :2]) * 5  # what padded frames contain never matters
    noisy["action"][0, :2] = torch.randn_like(noisy["action"][0, :2]) * 5
    zeros = {k: v.clone() for k, v in batch.items()}
    zeros[IMAGE][0, :2], zeros["action"][0, :2] = 0.0, 0.0
    with torch.no_grad():
        a, b = policy.training_feature(noisy)[0], policy.training_feature(zeros)[0]
        changed = dict(batch, **{IMAGE: batch[IMAGE].clone()})
        changed[IMAGE][0, 2] += 1.0  # a real history frame does matter
        c = policy.training_feature(changed)[0]
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    assert (c[0] - b[0]).abs().max() > 1e-3


@pytest.mark.parametrize("stride", [1, 2])
def test_ring_buffer_equals_recomputing_the_history(stride):
    """At each step, f_t from the memory = f_t from the raw past frames and executed actions via the
    training path (LeRobot's delta-index layout with pads before the episode start)."""
    history = 3
    policy = make_policy(history, history_stride=stride, n_action_steps=1).eval()
    generator = torch.Generator().manual_seed(1)
    frames = torch.rand(9, 2, 3, SIZE, SIZE, generator=generator)  # (T, B, 3, H, W)
    language = {k: v for k, v in training_batch(0).items() if k.startswith("observation.language")}
    executed = []
    policy.reset()
    with torch.no_grad():
        for t in range(9):
            obs = {IMAGE: frames[t], **language}
            current_tokens, pooled = policy._current(obs)
            from_memory = policy.memory_feature(obs, current_tokens, pooled)[0]
            offsets = [*history_indices(history, stride), 0]
            indices = [max(t + o, 0) for o in offsets]
            pad = torch.tensor([t + o < 0 for o in offsets])
            batch = {
                IMAGE: frames[indices].transpose(0, 1),
                f"{IMAGE}_is_pad": pad.expand(2, -1),
                "action": torch.stack(
                    [
                        executed[i] if t + o >= 0 else torch.zeros(2, ACTION_DIM)
                        for o, i in zip(offsets[:-1], indices, strict=False)
                    ]
                    + [torch.zeros(2, ACTION_DIM)] * CHUNK,
                    dim=1,
                ),  # fmt: skip
                "action_is_pad": torch.cat([pad[:-1], torch.zeros(CHUNK, dtype=torch.bool)]).expand(2, -1),
                **language,
            }
            recomputed = policy.training_feature(batch)[0]
            torch.testing.assert_close(from_memory, recomputed, rtol=1e-5, atol=1e-5)
            executed.append(policy.select_action(obs))
    policy.reset()
    assert policy.memory.frames is None


def test_ddim_is_deterministic_and_cfg_changes_the_sample():
    head = DiTActionHead(ACTION_DIM, CHUNK, 16, width=16, depth=1, num_heads=2, num_inference_steps=4)
    torch.nn.init.normal_(head.uncond, std=1.0)
    cond, noise = torch.randn(3, 16), torch.randn(3, CHUNK, ACTION_DIM)
    head.eval()
    assert torch.equal(head.sample(cond, noise=noise), head.sample(cond, noise=noise))
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(head.sample(cond, generator=g1), head.sample(cond, generator=g2))
    batches = []
    original = head.predict_noise
    head.predict_noise = lambda x, t, c: batches.append(x.shape[0]) or original(x, t, c)
    unguided = head.sample(cond, noise=noise, cfg_scale=1.0)
    assert set(batches) == {3}  # one conditional pass per step
    batches.clear()
    guided = head.sample(cond, noise=noise, cfg_scale=1.5)
    assert set(batches) == {6}  # conditional + unconditional, batched
    assert not torch.allclose(guided, unguided)
    with pytest.raises(ValueError, match=r"`cond_dropout` must be in \[0, 1\)"):
        DiTActionHead(ACTION_DIM, CHUNK, 16, cond_dropout=1.0)


def test_loss_repeats_diffusion_steps_and_masks_padded_chunk_steps():
    """An oracle eps_theta that is exact at real chunk steps and wrong at padded ones: zero loss with the mask."""
    head = DiTActionHead(ACTION_DIM, CHUNK, 16, width=16, depth=1, num_heads=2, repeated_diffusion_steps=8)
    actions, cond = torch.randn(2, CHUNK, ACTION_DIM), torch.randn(2, 16)
    mask = torch.ones(2, CHUNK, dtype=torch.bool)
    mask[1, 2:] = False
    drawn, calls = [], []
    original_randn = torch.randn_like

    def record_noise(tensor):
        drawn.append(original_randn(tensor))
        return drawn[-1]

    def oracle(noisy, timesteps, c):
        calls.append(noisy.shape[0])
        wrong = drawn[-1].clone()
        wrong[:, 2:] += 3.0  # wrong everywhere past step 2 ...
        wrong[0::2, 2:] = drawn[-1][0::2, 2:]  # ... except for sample 0 (rows 0, 2, 4, ... of the repeats)
        return wrong

    head.predict_noise = oracle
    torch.randn_like = record_noise
    try:
        masked = head.loss(actions, cond, mask)
        unmasked = head.loss(actions, cond, None)
    finally:
        torch.randn_like = original_randn
    assert calls == [16, 16]  # 8 diffusion timesteps per sample, batched
    assert masked.tolist() == [0.0, 0.0] and unmasked[0] == 0 and unmasked[1] > 0


def test_shorter_history_keeps_the_most_recent_steps():
    mask = torch.ones(500, 8, dtype=torch.bool)
    out = shorter_history(mask, 0.2, torch.Generator().manual_seed(0))
    shortened = out.sum(-1) < 8
    assert 0.1 < shortened.float().mean() < 0.3
    kept = out[shortened]
    assert (kept.sum(-1) >= 1).all() and (kept.sum(-1) <= 7).all()
    assert all(row[-int(row.sum()) :].all() for row in kept)  # the last l steps, l in 1..K-1
    assert torch.equal(shorter_history(mask, 0.0), mask)


def test_history_buffer_offsets_and_reset():
    buffer = HistoryBuffer(length=2, stride=2)
    for step in range(5):
        buffer.push(torch.full((1, 1, 1), float(step)), torch.full((1, 1), float(step)))
    frames, actions, mask = buffer.history(1, (1, 1), 1, "cpu", torch.float32)
    assert frames.flatten().tolist() == [1.0, 3.0] and mask.all()  # t = 5: t - 4, t - 2
    buffer.reset()
    assert not buffer.history(1, (1, 1), 1, "cpu", torch.float32)[2].any()


def test_save_load_round_trip_and_feedback_learning_step(tmp_path):
    policy = make_policy(2)
    policy.save_pretrained(tmp_path)
    loaded = MVPPolicy.from_pretrained(tmp_path)
    assert loaded.config.type == "mvp" and loaded.config.history_length == 2
    for name, tensor in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    batch = current(training_batch(2), 2)
    noise = torch.randn(2, CHUNK, ACTION_DIM)
    assert torch.equal(
        loaded.predict_action_chunk(batch, noise=noise), policy.eval().predict_action_chunk(batch, noise=noise)
    )
    stats = {"action": {"q01": -torch.ones(ACTION_DIM), "q99": torch.ones(ACTION_DIM),
                        "min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)}}  # fmt: skip
    pre, _ = make_mvp_pre_post_processors(policy.config, stats)
    so3 = next(s for s in pre.steps if type(s).__name__ == "SO3AugmentationStep")
    assert (so3.mode, so3.max_angle_deg, so3.action_layout) == ("z", 45.0, "xyz_gripper")
    raw = {IMAGE: torch.rand(2, 3, 3, SIZE, SIZE), "action": torch.randn(2, 2 + CHUNK, ACTION_DIM) * 0.1,
           "task": ["go", "go"]}  # fmt: skip
    out = pre(dict(raw))
    rotation = so3.last_rotation  # one R per sample, applied to its past actions and its chunk alike
    expected = torch.einsum("bij,btj->bti", rotation, raw["action"][..., :3])
    # the normalizer holds the dataset's own stats (here [-1, 1]: the identity) ...
    torch.testing.assert_close(out["action"][..., :3], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["action"][..., 3], raw["action"][..., 3])  # gripper untouched
    # ... and the model maps to the rotation-covering range: x, y (mixed by z rotations) share +-sqrt(1^2 + 1^2)
    policy.model.set_action_stats(stats["action"])
    covered = policy.model.to_covering(out["action"])
    torch.testing.assert_close(covered[..., :2], expected[..., :2] / 2**0.5, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(covered[..., 2:], out["action"][..., 2:])
    edge = policy.model.from_covering(torch.ones(1, 1, ACTION_DIM))  # the covering range's edge is +-sqrt(2) in x, y
    torch.testing.assert_close(edge, torch.tensor([[[2**0.5, 2**0.5, 1.0, 1.0]]]), rtol=1e-5, atol=1e-6)


def test_covering_map_follows_the_training_datasets_stats_and_is_saved(tmp_path):
    """lerobot-train fine-tuning from an MVP checkpoint hands its normalizer the new dataset's raw stats (it
    overrides the saved ones) and passes the same stats to the policy: the covering map follows them. At
    evaluation (no stats) the checkpoint's map is used."""
    from lerobot_vla_ext.methods.action_layout import covering_affine

    old = {"q01": -torch.ones(ACTION_DIM), "q99": torch.ones(ACTION_DIM), "min": -torch.ones(ACTION_DIM),
           "max": torch.ones(ACTION_DIM)}  # fmt: skip
    new = {key: value * 3 for key, value in old.items()}
    policy = MVPPolicy(make_config(2), dataset_stats={"action": old})
    policy.save_pretrained(tmp_path)
    scale, shift = covering_affine(old, "xyz_gripper", "z", "QUANTILES")
    assert torch.equal(policy.model.covering_scale, scale) and torch.allclose(scale[:2], torch.tensor(2**-0.5))
    evaluated = MVPPolicy.from_pretrained(tmp_path)
    assert torch.equal(evaluated.model.covering_scale, scale) and torch.equal(evaluated.model.covering_shift, shift)
    finetuned = MVPPolicy.from_pretrained(tmp_path, dataset_stats={"action": {"q01": new["q01"] - 1,
                                                                             "q99": new["q99"]}})  # fmt: skip
    # by hand: q01 -4, q99 3 normalize x to n = 2 (x + 4) / 7 - 1; z rotations mix x and y, so both are covered
    # by +-r, r = sqrt(4^2 + 4^2), and covering = x / r = n * 3.5 / r + (3.5 - 4) / r; z and the gripper keep n
    r = (4**2 + 4**2) ** 0.5
    torch.testing.assert_close(finetuned.model.covering_scale, torch.tensor([3.5 / r, 3.5 / r, 1.0, 1.0]))
    torch.testing.assert_close(finetuned.model.covering_shift, torch.tensor([-0.5 / r, -0.5 / r, 0.0, 0.0]))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(history_length=-1), r"`--policy.history_length` must be an integer in \[0, 1024\]. Got -1"),
        (dict(history_stride=0), r"`--policy.history_stride` must be an integer >= 1. Got 0"),
        (dict(pool_size=(0, 2)), r"`--policy.pool_size` must be an integer >= 1. Got 0"),
        (dict(so3_mode="yaw"), r"`--policy.so3_mode` must be one of"),
        (dict(action_layout="xyz_quat"), r"`--policy.action_layout` must be one of"),
        (dict(cfg_scale=0.5), r"`--policy.cfg_scale \(1 = no guidance\)` must be a finite number >= 1"),
        (dict(vision_backbones=("resnet",)), r"`--policy.vision_backbones` 'resnet' is neither a hub name"),
        (
            dict(action_layout="xyz_rpy_gripper"),
            r"`--policy.action_layout` 'xyz_rpy_gripper' is 7-D but the action feature is 4-D",
        ),
    ],
)
def test_bad_config_values_name_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        make_policy(2, **overrides)


def test_defaults_are_the_papers():
    config = MVPConfig()
    assert (config.history_length, config.pool_size, config.shorter_history_prob) == (8, (4, 4), 0.2)
    assert (config.num_train_timesteps, config.beta_schedule, config.num_inference_steps) == (
        100,
        "squaredcos_cap_v2",
        10,
    )
    assert (config.cfg_scale, config.cond_dropout, config.repeated_diffusion_steps, config.chunk_size) == (
        1.5,
        0.1,
        8,
        16,
    )
    assert (config.dit_width, config.dit_depth, config.dit_heads) == (768, 12, 12)
    assert (config.so3_mode, config.so3_max_angle_deg, config.optimizer_lr, config.optimizer_weight_decay) == (
        "z", 45.0, 2e-5, 0.0,
    )  # fmt: skip
    assert config.get_scheduler_preset() is None and config.normalization_mapping["ACTION"].value == "QUANTILES"


def test_attention_shares_sum_and_masked_history_gets_none():
    from lerobot_vla_ext.tools.attention import cognition_attention_shares

    policy = make_policy(3).eval()
    batch = training_batch(3, pad_first=3)  # sample 0: no history at all
    with torch.no_grad():
        _, (attentions, segments, mask) = policy.training_feature(batch, output_attentions=True)
    shares = cognition_attention_shares(attentions, segments)
    assert shares.shape == (2, 4) and (shares >= 0).all() and (shares.sum(-1) <= 1 + 1e-5).all()
    assert shares[0, 1] == 0 and shares[0, 2] == 0  # past frames, past actions of a padded history
    assert shares[1, 1] > 0 and shares[1, 2] > 0
    with pytest.raises(ValueError, match=r"`layers` must be 'all' or 'last'"):
        cognition_attention_shares(attentions, segments, "first")


def test_the_lm_attends_with_sdpa_and_switches_to_eager_only_for_attention_weights():
    policy = make_policy(3).eval()
    language_model = policy.model.language_model
    batch = training_batch(3, pad_first=1)
    assert language_model.config._attn_implementation == "sdpa"
    with torch.no_grad():
        fast, none = policy.training_feature(batch)
        eager, (attentions, _, _) = policy.training_feature(batch, output_attentions=True)
    assert none is None and len(attentions) == language_model.config.num_hidden_layers
    assert language_model.config._attn_implementation == "sdpa"  # restored after the analysis pass
    torch.testing.assert_close(fast, eager, rtol=1e-4, atol=1e-5)  # the same attention, two kernels


def test_attention_cli(tmp_path, capsys):
    import json

    from lerobot.policies.factory import make_policy as build
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_vla_ext.data.memory_cue import MemoryCueMakerConfig, make_memory_cue_dataset
    from lerobot_vla_ext.tools.attention import main as attention_main

    dataset = make_memory_cue_dataset(MemoryCueMakerConfig(root=tmp_path / "cue", episodes=3))
    config = make_config(2, input_features={}, output_features={}, vision_backbones=("cnn_tiny",))
    policy = build(config, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "shares.json"
    assert attention_main([f"--policy.path={tmp_path / 'ckpt'}", f"--dataset.root={dataset.root}",
                           "--num-samples=4", f"--output={out}"]) == 0  # fmt: skip
    shares = next(iter(json.loads(out.read_text()).values()))
    assert set(shares) == {"current frame", "past frames", "past actions", "language"}
    assert "| current frame |" in capsys.readouterr().out


def test_interleave_follows_eq_9_token_by_token():
    """Eq. 9: [l, AP(f_o,t-K), f_a,t-K, ..., AP(f_o,t-1), f_a,t-1, f_o,t, c], checked against a hand-built
    sequence of labelled tokens (a wrong order or a misplaced action token fails)."""
    from lerobot_vla_ext.methods.memory import COGNITION, CURRENT, LANGUAGE, PAST_ACTION, PAST_FRAME, interleave

    batch, steps, pooled, dim = 1, 2, 3, 1

    def tokens(*values):
        return torch.tensor(values, dtype=torch.float32).reshape(batch, -1, dim)

    language = tokens(100, 101)
    past_frames = torch.tensor([[[[10], [11], [12]], [[20], [21], [22]]]], dtype=torch.float32)  # (B, K, P, D)
    past_actions = torch.tensor([[[19], [29]]], dtype=torch.float32)  # (B, K, D): a_{t-2}, a_{t-1}
    current = tokens(30, 31)
    cognition = torch.tensor([99.0])
    mask = torch.tensor([[False, True]])  # the older step is padded
    embeddings, attention, segments = interleave(language, torch.ones(1, 2), past_frames, past_actions, mask,
                                                 current, cognition)  # fmt: skip
    assert embeddings[0, :, 0].tolist() == [100, 101, 10, 11, 12, 19, 20, 21, 22, 29, 30, 31, 99]
    assert segments.tolist() == [LANGUAGE] * 2 + ([PAST_FRAME] * pooled + [PAST_ACTION]) * steps + [CURRENT] * 2 + [
        COGNITION
    ]
    assert attention[0].tolist() == [True, True] + [False] * 4 + [True] * 4 + [True] * 3


def test_the_current_frame_is_unpooled_and_past_frames_are_pooled_to_the_grid():
    """f_o,t keeps every patch token; AP(f_o,t-k) has pool_size[0] x pool_size[1] tokens per camera."""
    policy = make_policy(history=2, pool_size=(2, 1))
    full, pooled = policy.model.encode_frames([torch.rand(3, 3, SIZE, SIZE)])
    grid = policy.model.visual(torch.rand(1, 3, SIZE, SIZE)).shape[1:3]  # (h, w) of the first encoder
    assert full.shape[1] == grid[0] * grid[1] > pooled.shape[1] == 2 * 1
    batch = training_batch(2)
    current, past_frames, *_ = policy._training_inputs(batch)
    assert current.shape[1] == grid[0] * grid[1] and past_frames.shape[1:3] == (2, 2)  # K = 2 steps of 2 tokens


def test_the_attention_analysis_never_augments_its_inputs(tmp_path, monkeypatch):
    """The saved preprocessor of an SO(3)-trained checkpoint records `training=True`; the analysis must still
    see the unrotated history (it used to rotate the past actions of SO(3) checkpoints only)."""
    from lerobot.policies.factory import make_policy as build
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_vla_ext.data.memory_cue import MemoryCueMakerConfig, make_memory_cue_dataset
    from lerobot_vla_ext.tools import attention
    from lerobot_vla_ext.transforms import SO3AugmentationStep

    dataset = make_memory_cue_dataset(MemoryCueMakerConfig(root=tmp_path / "cue", episodes=3))
    config = make_config(2, input_features={}, output_features={}, vision_backbones=("cnn_tiny",), so3_mode="z")
    policy = build(config, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path / "ckpt")
    calls, real = [], SO3AugmentationStep.__call__

    def recording(self, transition):
        calls.append(self.is_active(transition))
        return real(self, transition)

    monkeypatch.setattr(SO3AugmentationStep, "__call__", recording)
    attention.sample_batches(str(tmp_path / "ckpt"), str(dataset.root), "local/cue", num_samples=4)
    assert calls and not any(calls)  # the step ran and never acted


def test_cameras_of_one_size_are_encoded_in_one_batch_with_the_same_tokens():
    policy = make_policy(0).eval()
    generator = torch.Generator().manual_seed(3)
    cameras = [torch.rand(2, 3, SIZE, SIZE, generator=generator) for _ in range(2)]
    calls = []
    policy.model.visual.register_forward_hook(lambda module, args, output: calls.append(args[0].shape[0]))
    with torch.no_grad():
        full, pooled = policy.model.encode_frames(cameras)
        alone = [policy.model.visual(camera) for camera in cameras]
    assert calls[0] == 4  # both cameras' frames in the first (batched) call
    grid = alone[0].shape[1] * alone[0].shape[2]
    for index, camera_grid in enumerate(alone):  # camera order along the tokens, as per-camera passes give it
        torch.testing.assert_close(full[:, index * grid : (index + 1) * grid], camera_grid.flatten(1, 2),
                                   rtol=1e-5, atol=1e-6)  # fmt: skip
    assert pooled.shape[1] == 2 * 4  # 2 x 2 pooled tokens per camera


def test_mvp_refuses_a_checkpoint_of_another_type(tmp_path):
    """`mvp --policy.pretrained_path=<a vla_ext_pi05 checkpoint>` used to load no tensor (two WARNING lines) and
    train from random weights while config.json named the pi0.5 path."""
    from conftest import MVP_TINY_OPTIONS, make_pi_config, pi_features
    from lerobot_policy_vla_ext import MVPConfig, MVPPolicy, VLAExtPI05Policy

    from lerobot_vla_ext.checks import ConfigError

    VLAExtPI05Policy(make_pi_config("vla_ext_pi05")).save_pretrained(tmp_path / "pi05")
    config = MVPConfig(**MVP_TINY_OPTIONS, action_layout="xyz_gripper", **pi_features())
    with pytest.raises(ConfigError, match=r"is a `vla_ext_pi05` checkpoint, and `mvp` shares no weights with it"):
        MVPPolicy.from_pretrained(tmp_path / "pi05", config=config)
