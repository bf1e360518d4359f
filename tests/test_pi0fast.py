"""`vla_ext_pi0fast`: LeRobot's module tree at LeRobot's sizes, the offline tokenizers end to end, strict and
bit-exact save / load with the FAST tokenizer inside the checkpoint, clear errors, and the real CLIs."""

from __future__ import annotations

import json
import shutil

import lerobot_policy_vla_ext  # noqa: F401  (registers the policy types)
import numpy as np
import pytest
import torch
from conftest import BIN, MW_TASK, PI_TINY_FLAGS, eval_metaworld_cli, run_cli
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig
from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy, PI0FastPytorch
from lerobot.utils.constants import ACTION_TOKEN_MASK, ACTION_TOKENS
from lerobot_policy_vla_ext import VLAExtPI0FastConfig, VLAExtPI0FastPolicy
from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi0fast import ACTION_TOKENIZER_DIR, VLAExtPI0FastPytorch
from test_fast_tokenizer import smooth_chunks

from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer
from lerobot_vla_ext.checks import ConfigError

CHUNK = 5
TINY = dict(paligemma_size="gemma_tiny", vision_variant="siglip_tiny", text_tokenizer_name="lerobot_vla_ext/"
            "byte-tokenizer-fast", image_resolution=(32, 32), dtype=torch.float32, chunk_size=CHUNK,
            n_action_steps=CHUNK, tokenizer_max_length=64, max_action_tokens=40, max_decoding_steps=30, device="cpu",
            push_to_hub=False)  # fmt: skip


@pytest.fixture(scope="module")
def fast_folder(tmp_path_factory, metaworld_dataset):
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main

    folder = tmp_path_factory.mktemp("fast") / "tokenizer"
    args = [f"--dataset.root={metaworld_dataset.root}", f"--chunk_size={CHUNK}", "--vocab_size=512",
            f"--output_dir={folder}"]  # fmt: skip
    assert main(args) == 0
    return folder


def _shapes(module) -> dict:
    return {name: (tuple(t.shape), t.dtype) for name, t in module.state_dict().items()}


def test_default_sizes_build_lerobot_pi0fast_module_tree_on_meta():
    """Same parameter names, shapes and dtypes as LeRobot's PI0Fast (so pi0fast_base-style checkpoints load)."""
    with torch.device("meta"):
        reference = _shapes(PI0FastPytorch(PI0FastConfig(dtype=torch.float32)))
        ours = _shapes(VLAExtPI0FastPytorch(VLAExtPI0FastConfig(dtype=torch.float32)))
    assert ours == reference


def _batch(dataset, preprocessor, count: int = 4, with_action: bool = True):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    chunked = LeRobotDataset(dataset.repo_id, root=dataset.root,
                             delta_timestamps={"action": [i / dataset.fps for i in range(CHUNK)]})  # fmt: skip
    raw = torch.utils.data.default_collate([chunked[i] for i in range(count)])
    if not with_action:
        raw = {k: v for k, v in raw.items() if k.startswith("observation") or k == "task"}
    return preprocessor(raw)


def test_trains_decodes_and_loads_bit_exact_with_its_own_tokenizer_copy(metaworld_dataset, fast_folder, tmp_path):
    config = VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(fast_folder))
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=metaworld_dataset.meta)
    pre, _ = make_pre_post_processors(config, dataset_stats=metaworld_dataset.meta.stats)
    batch = _batch(metaworld_dataset, pre)
    tokens, mask = batch[ACTION_TOKENS], batch[ACTION_TOKEN_MASK]
    fast = FASTActionTokenizer.from_pretrained(fast_folder)
    expected = fast(batch["action"])  # the normalized chunk's FAST tokens, written as text tokens after "Action: "
    vocab = len(policy._paligemma_tokenizer)
    first = tokens[0, 9 : 9 + len(expected[0])]
    assert first.tolist() == [vocab - 1 - config.fast_skip_tokens - t for t in expected[0]]
    assert int(mask[0].sum()) == 1 + 8 + len(expected[0]) + 2  # <bos>, "Action: ", FAST tokens, "|", <eos>
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and info["ce_loss"] > 0

    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / ACTION_TOKENIZER_DIR / "tokenizer.json").is_file()
    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "ckpt", moved)
    shutil.rmtree(tmp_path / "ckpt")
    loaded = VLAExtPI0FastPolicy.from_pretrained(moved)  # the fitted folder's path is not needed any more
    assert loaded.config.action_tokenizer_name == str(moved / ACTION_TOKENIZER_DIR)
    state, reloaded = policy.state_dict(), loaded.state_dict()
    assert state.keys() == reloaded.keys() and all(torch.equal(state[k], reloaded[k]) for k in state)
    observation = _batch(metaworld_dataset, pre, with_action=False)
    policy.eval()
    chunk = policy.predict_action_chunk(observation)
    assert chunk.shape == (4, CHUNK, 4)  # decoded as chunk_size actions
    assert torch.equal(chunk, loaded.predict_action_chunk(observation))  # greedy decoding: identical


def test_bad_settings_name_the_flag_and_the_fix(fast_folder, metaworld_dataset):
    meta = metaworld_dataset.meta
    with pytest.raises(ConfigError, match="`--policy.action_tokenizer_name` is not set: fit a FAST tokenizer"):
        make_policy(VLAExtPI0FastConfig(**TINY), ds_meta=metaworld_dataset.meta)
    with pytest.raises(ConfigError, match="fitted on chunks of 5 actions, but `--policy.chunk_size` is 8"):
        eight = {**TINY, "chunk_size": 8, "n_action_steps": 8}
        make_policy(VLAExtPI0FastConfig(**eight, action_tokenizer_name=str(fast_folder)), ds_meta=meta)
    wider = FASTActionTokenizer.fit(smooth_chunks(50, CHUNK, dim=7), normalization="QUANTILES")
    folder = wider.save_pretrained(fast_folder.parent / "seven_dims")
    with pytest.raises(ConfigError, match="was fitted on 7-D actions, but the dataset's actions are 4-D"):
        make_policy(VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(folder)), ds_meta=meta)
    other = FASTActionTokenizer.fit(smooth_chunks(50, CHUNK), normalization="MEAN_STD")
    folder = other.save_pretrained(fast_folder.parent / "mean_std")
    with pytest.raises(ConfigError, match="fitted on MEAN_STD-normalized actions.*QUANTILES"):
        make_policy(VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(folder)), ds_meta=metaworld_dataset.meta)
    with pytest.raises(ConfigError, match="has no room for FAST action tokens"):
        VLAExtPI0FastConfig(**{**TINY, "text_tokenizer_name": "lerobot_vla_ext/byte-tokenizer"})
    large = FASTActionTokenizer.fit(smooth_chunks(50, CHUNK), scale=300.0, vocab_size=2048, normalization="QUANTILES")
    folder = large.save_pretrained(fast_folder.parent / "large")  # more tokens than the byte tokenizer reserves
    with pytest.raises(ConfigError, match=r"has \d{4} tokens, but `--policy.text_tokenizer_name` .* has room for 1024 "
                                          r"after `--policy.fast_skip_tokens` 128"):  # fmt: skip
        make_policy(VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(folder)), ds_meta=meta)


def test_lerobots_detokenize_decodes_what_the_processor_wrote_with_physical_intelligences_tokenizer(
    metaworld_dataset, tmp_path
):
    """The universal tokenizer's files (hub-shaped) through our processor (the normalized chunk's FAST tokens
    written as text tokens) and back through LeRobot's own `detokenize_actions` ("Action: " removed, cut at
    "|", text ids to FAST ids, its relaxed decoder): the chunk, rounded as FAST rounds."""
    from hub_fixtures import universal_fast_tokenizer
    from scipy.fft import dct, idct

    folder = universal_fast_tokenizer(tmp_path / "fast", 2 * smooth_chunks(300, CHUNK))
    config = VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(folder))
    assert config.normalization_mapping["STATE"].value == "QUANTILES"  # the prompt's 256 bins span [-1, 1]
    policy = make_policy(config, ds_meta=metaworld_dataset.meta)
    assert policy.action_tokenizer.layout == "universal"
    pre, _ = make_pre_post_processors(config, dataset_stats=metaworld_dataset.meta.stats)
    batch = _batch(metaworld_dataset, pre)
    generated = batch[ACTION_TOKENS][:, 1:]  # what decoding emits after the prompt: "Action: " ... "|" <eos> <pad>
    decoded = policy.detokenize_actions(generated, action_horizon=CHUNK, action_dim=4)
    action = batch["action"].double().numpy()
    rounded = idct(np.around(dct(action, axis=1, norm="ortho") * 10.0) / 10.0, axis=1, norm="ortho")
    torch.testing.assert_close(decoded.double(), torch.from_numpy(rounded), rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", ["vla_ext_pi0fast", "swol_pi0fast"])
def test_train_then_eval_through_the_real_clis(metaworld_dataset, fast_folder, tmp_path, policy_type):
    dropped = ("--policy.action_expert_size", "--policy.text_tokenizer_name", "--policy.num_inference_steps",
               "--policy.chunk_size", "--policy.n_action_steps")  # fmt: skip
    flags = [f for f in PI_TINY_FLAGS if not f.startswith(dropped)]
    command = [
        str(BIN / "lerobot-train"), f"--policy.type={policy_type}", *flags,
        *(["--policy.swol_target_layer=1"] if policy_type == "swol_pi0fast" else []),
        "--policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer-fast",
        f"--policy.action_tokenizer_name={fast_folder}", f"--policy.chunk_size={CHUNK}",
        f"--policy.n_action_steps={CHUNK}", "--policy.max_action_tokens=40", "--policy.max_decoding_steps=30",
        "--dataset.repo_id=local/metaworld", f"--dataset.root={metaworld_dataset.root}", "--env.type=vla_ext_metaworld",
        f"--env.task={MW_TASK}", "--env_eval_freq=0", "--steps=3", "--batch_size=2", "--num_workers=0",
        "--save_freq=3", "--log_freq=1", "--trackio.enable=false", f"--output_dir={tmp_path / 'train'}",
    ]  # fmt: skip
    output = run_cli(command, cwd=tmp_path)
    assert "ce_loss:" in output and ("swol_loss:" in output) == (policy_type == "swol_pi0fast")
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["type"] == policy_type
    steps = [s["registry_name"] for s in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]]
    assert "lerobot_vla_ext_fast_action_tokenizer" in steps and "lerobot_vla_ext_tokenizer" in steps
    info, _ = eval_metaworld_cli(checkpoint, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2


# --- SWOL on pi0-FAST ----------------------------------------------------------------------------------------
def _swol_pair(fast_folder, meta):
    """A tiny vla_ext_pi0fast and its swol_pi0fast holding the same base weights."""
    from lerobot_policy_vla_ext import SWOLPI0FastConfig

    torch.manual_seed(0)
    plain = make_policy(VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(fast_folder)), ds_meta=meta)
    swol = make_policy(SWOLPI0FastConfig(**TINY, action_tokenizer_name=str(fast_folder), swol_target_layer=1),
                       ds_meta=meta)  # fmt: skip
    missing, unexpected = swol.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(key.startswith("model.swol_predictor.") for key in missing) and not unexpected
    return plain, swol


def _swol_batch(policy, dataset, count: int = 4) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    deltas = resolve_delta_timestamps(policy.config, dataset.meta)
    frames = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=deltas)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    return pre(torch.utils.data.default_collate([frames[i] for i in range(count)]))


def test_swol_reads_the_perception_tokens_of_pi0fasts_single_sequence(metaworld_dataset, fast_folder):
    """Z_P in pi0-FAST's training pass (images + language + action tokens) equals the perception-only pass at
    every real perception token: the action tokens come after them and are never attended to by them."""
    from lerobot_vla_ext.backbones.vlm_layers import run_vlm_layers
    from lerobot_vla_ext.methods.swol import FUTURE, capture_stream

    _, swol = _swol_pair(fast_folder, metaworld_dataset.meta)
    batch = _swol_batch(swol, metaworld_dataset)
    assert any(key.startswith(FUTURE) for key in batch) and FUTURE + "observation.language.tokens" in batch
    assert not torch.equal(batch[FUTURE + "observation.language.tokens"], batch["observation.language.tokens"])
    lm = swol.model.paligemma_with_expert.paligemma.model.language_model
    images, img_masks = swol._preprocess_images(batch)
    embs, pad, mask_4d, positions = swol._perception_pass(images, img_masks, batch["observation.language.tokens"],
                                                          batch["observation.language.attention_mask"])  # fmt: skip
    with torch.no_grad():
        for layer in (1, len(lm.layers)):
            with capture_stream(lm, layer) as captured:
                PI0FastPolicy.forward(swol, batch)
            explicit = run_vlm_layers(lm, embs, 0, layer, mask_4d, positions)
            perception = captured[0][:, : pad.shape[1]]
            torch.testing.assert_close(perception[pad], explicit[pad], rtol=1e-5, atol=1e-5)


def test_swol_pi0fast_trains_with_both_terms_and_infers_as_its_base(metaworld_dataset, fast_folder):
    plain, swol = _swol_pair(fast_folder, metaworld_dataset.meta)
    batch = _swol_batch(swol, metaworld_dataset)
    swol.train()
    loss, info = swol.forward(batch)
    assert info["swol_loss"] > 0
    with torch.no_grad():  # the base term is the plain pi0-FAST's own cross-entropy on the same weights and frames
        base, _ = PI0FastPolicy.forward(plain, batch)
    assert loss.item() == pytest.approx(base.item() + swol.config.swol_weight * info["swol_loss"], rel=1e-5)
    loss.backward()
    assert swol.model.swol_predictor.net[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="reduction='mean' only"):
        swol.forward(batch, reduction="none")
    pre, _ = make_pre_post_processors(plain.config, dataset_stats=metaworld_dataset.meta.stats)
    observation = _batch(metaworld_dataset, pre, with_action=False)
    plain.eval()
    swol.eval()
    assert torch.equal(swol.predict_action_chunk(observation), plain.predict_action_chunk(observation))


def test_swol_pi0fast_trains_under_gradient_checkpointing_as_without(metaworld_dataset, fast_folder):
    """The paper config checkpoints activations: SWOL's extra pass must not run between the base's forward
    and the backward that recomputes it (autograd refused: "a different number of tensors was saved")."""
    from lerobot_policy_vla_ext import SWOLPI0FastConfig

    grads = []
    for checkpointing in (False, True):
        torch.manual_seed(0)
        config = SWOLPI0FastConfig(**TINY, action_tokenizer_name=str(fast_folder), swol_target_layer=1,
                                   gradient_checkpointing=checkpointing)  # fmt: skip
        policy = make_policy(config, ds_meta=metaworld_dataset.meta)
        policy.train()
        policy.forward(_swol_batch(policy, metaworld_dataset))[0].backward()
        grads.append(policy.model.swol_predictor.net[0].weight.grad)
    torch.testing.assert_close(grads[1], grads[0])


def _sequences(policy_config, dataset) -> tuple[list[list[int]], list[list[int]]]:
    """(the real prompt tokens, the real action tokens) of each training sample, as the model reads them."""
    from lerobot.utils.constants import ACTION_TOKEN_MASK, ACTION_TOKENS

    pre, _ = make_pre_post_processors(policy_config, dataset_stats=dataset.meta.stats)
    batch = _batch(dataset, pre, count=2)
    tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"].bool()
    actions, action_mask = batch[ACTION_TOKENS], batch[ACTION_TOKEN_MASK].bool()
    return ([t[m].tolist() for t, m in zip(tokens, mask, strict=True)],
            [a[m].tolist() for a, m in zip(actions, action_mask, strict=True)])  # fmt: skip


def test_the_openpi_prompt_has_one_bos_a_lower_cased_task_and_the_postfix_right_after_it(metaworld_dataset,
                                                                                       fast_folder):  # fmt: skip
    """openpi (what pi0fast_base learned): [BOS, "Task: <task lower-cased>, State: ...;\\n", "Action: ", FAST, "|",
    EOS]; LeRobot 0.7.1: the task as given, a second BOS before "Action: ". Under "openpi" the loss over the action
    tokens predicts "Action" from the prompt's last token, which heads them."""
    from lerobot.policies.factory import make_policy

    from lerobot_vla_ext.backbones.tokenizers import action_side_tokenizer

    sequences = {}
    for style in ("lerobot", "openpi"):
        config = VLAExtPI0FastConfig(**{**TINY, "tokenizer_max_length": 160}, action_tokenizer_name=str(fast_folder),
                                     prompt_style=style)  # the byte tokenizer: one token per character  # fmt: skip
        policy = make_policy(config, ds_meta=metaworld_dataset.meta)
        sequences[style] = _sequences(policy.config, metaworld_dataset)
    tokenizer = action_side_tokenizer(TINY["text_tokenizer_name"])
    bos = tokenizer.bos_token_id
    for sample in range(2):
        (prompt, actions), (openpi_prompt, openpi_actions) = (
            [sequences[s][0][sample], sequences[s][1][sample]] for s in ("lerobot", "openpi"))  # fmt: skip
        lerobot_seq, openpi_seq = prompt + actions, openpi_prompt + openpi_actions
        assert lerobot_seq.count(bos) == 2 and openpi_seq.count(bos) == 1 and openpi_seq[0] == bos
        assert openpi_actions[1:] == actions[1:] and openpi_actions[0] == openpi_seq[len(openpi_prompt)]
        text, openpi_text = tokenizer.decode(prompt), tokenizer.decode(openpi_prompt + openpi_actions[:1])
        task = text.split("Task: ", 1)[1].split(", State:", 1)[0]
        assert task != task.lower() and openpi_text == text.replace(task, task.lower())  # only the task's case
        assert tokenizer.decode(openpi_actions[1:]).startswith("Action: ")  # right after the prompt's ";\n"
    from lerobot_vla_ext.tools.train_configs import config_path

    assert json.loads(config_path("swol_pi0fast_paper.json").read_text())["policy"]["prompt_style"] == "openpi"


def test_openpi_inference_decodes_from_the_prompts_last_token(fast_folder, metaworld_dataset):
    """LeRobot's samplers append a BOS to the prompt before decoding; under "openpi" it is left out."""
    from lerobot.policies.factory import make_policy

    config = VLAExtPI0FastConfig(**TINY, action_tokenizer_name=str(fast_folder), prompt_style="openpi")
    model = make_policy(config, ds_meta=metaworld_dataset.meta).model
    images = [torch.rand(1, 3, 32, 32)]
    masks = [torch.ones(1, dtype=torch.bool)]
    tokens, pad = torch.randint(4, 200, (1, 6)), torch.ones(1, 6, dtype=torch.bool)
    bos = torch.full((1, 1), model._require_paligemma_tokenizer().bos_token_id)
    with_bos = model.embed_prefix_fast(images, masks, torch.cat([tokens, bos], 1), torch.cat([pad, pad[:, :1]], 1))
    without = model.embed_prefix_fast(images, masks, tokens, pad)
    assert all(torch.equal(a, b) for a, b in zip(with_bos[:3], without[:3], strict=True))
