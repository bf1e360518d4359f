"""Layer-wise probes: extraction returns the layer asked for, the episode split, probes find the right layer, CLI."""

import csv
import subprocess

import lerobot_policy_vla_ext  # noqa: F401  (registers the policy types)
import pytest
import torch
from conftest import BIN, make_pi_batch, make_pi_config, make_synthetic_config, run_cli, save_pi_checkpoint
from lerobot.policies.factory import get_policy_class
from safetensors import safe_open

from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.data import make_synthetic_dataset
from lerobot_vla_ext.tools.probe_cli import main as probe_main
from lerobot_vla_ext.tools.probe_cli import parse_layers
from lerobot_vla_ext.tools.probes import (
    ProbeConfig,
    dynamics_probe,
    episode_split,
    next_frame_pairs,
    prefix_layer_features,
    semantic_probe,
    strided_frames,
)


@pytest.mark.parametrize("policy_type", ["vla_ext_pi05", "swol_pi0", "gf_vla"])
def test_extraction_returns_the_layer_asked_for(policy_type):
    torch.manual_seed(0)
    policy = get_policy_class(policy_type)(make_pi_config(policy_type)).eval()
    batch = make_pi_batch()
    features, mask = prefix_layer_features(policy, batch, [0, 1, 2])
    images, img_masks = policy._preprocess_images(batch)
    with torch.no_grad():
        embs, pad, att = policy.model.embed_prefix(
            images, img_masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"]
        )
        mask_4d, position_ids = prefix_attention(pad, att)
        lm = policy.model.paligemma_with_expert.paligemma.model.language_model
        reference = lm(inputs_embeds=embs, attention_mask=mask_4d, position_ids=position_ids, output_hidden_states=True)
        last = run_vlm_layers(lm, embs, 0, 2, mask_4d, position_ids)
    assert torch.equal(mask, pad)
    for layer in (0, 1):
        torch.testing.assert_close(features[layer], reference.hidden_states[layer], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(features[2], last, rtol=1e-6, atol=1e-6)


def test_episode_split_keeps_episodes_whole_and_tasks_on_both_sides():
    episodes = torch.tensor([e for e in range(12) for _ in range(5)])
    tasks = episodes % 3  # 4 episodes per task
    tasks[episodes == 11] = 3  # a task with a single episode stays in train
    test = episode_split(episodes, tasks, 0.2, seed=0)
    assert not set(episodes[test].tolist()) & set(episodes[~test].tolist())
    for task in (0, 1, 2):
        assert (test & (tasks == task)).any() and (~test & (tasks == task)).any()
    assert not (test & (tasks == 3)).any()
    assert torch.equal(test, episode_split(episodes, tasks, 0.2, seed=0))  # seeded


def test_next_frame_pairs_stay_inside_episodes():
    episodes = torch.tensor([0, 0, 0, 1, 1, 2])
    frames = torch.tensor([0, 1, 2, 0, 1, 0])
    first, second = next_frame_pairs(episodes, frames)
    assert list(zip(first.tolist(), second.tolist(), strict=True)) == [(0, 1), (1, 2), (3, 4)]


def test_a_frame_stride_keeps_every_kth_frame_and_the_frame_after_it():
    frames = torch.arange(10)
    assert strided_frames(frames, 4).nonzero().squeeze(-1).tolist() == [0, 1, 4, 5, 8, 9]
    assert strided_frames(frames, 1).all() and strided_frames(frames, 2).all()
    with pytest.raises(ValueError, match="`frame_stride` must be >= 1 .* Got 0"):
        ProbeConfig(frame_stride=0)


def test_probes_at_a_frame_stride_see_the_strided_frames_and_their_next_frame_pairs(monkeypatch):
    """The semantic probe gets the frames t = 0, k, 2k, ...; the dynamics probe the pairs (t, t + 1) from those t."""
    from lerobot_vla_ext.tools import probe_cli, probes

    seen = {}

    def semantic(x, mask, labels, test, config):
        seen["semantic"] = x[:, 0, 0].tolist()  # each token carries its frame's global index
        return {"train_accuracy": 1.0, "test_accuracy": 1.0}

    def dynamics(x, mask, actions, pairs, test, config):
        seen["dynamics"] = list(zip(x[pairs[0], 0, 0].tolist(), x[pairs[1], 0, 0].tolist(), strict=True))
        return {"train_mse": 0.0, "test_mse": 0.0}

    monkeypatch.setattr(probes, "semantic_probe", semantic)  # probe_cli reads them from there when it runs
    monkeypatch.setattr(probes, "dynamics_probe", dynamics)
    frame_index = torch.tensor([t for _ in range(4) for t in range(7)])
    episode_index = torch.arange(4).repeat_interleave(7)
    keep = strided_frames(frame_index, 3)  # what extraction keeps: t in {0, 1, 3, 4, 6}
    index = torch.arange(len(frame_index), dtype=torch.float32)[keep]
    features = {"layer_1": index[:, None, None].expand(-1, 2, 3), "mask": torch.ones(len(index), 2, dtype=torch.bool),
                "action": torch.zeros(len(index), 2), "frame_index": frame_index[keep],
                "episode_index": episode_index[keep], "task_index": episode_index[keep] % 2}  # fmt: skip
    probe_cli.probe_all(features, ProbeConfig(frame_stride=3, test_fraction=0.5))
    assert seen["semantic"] == [7 * e + t for e in range(4) for t in (0, 3, 6)]
    assert seen["dynamics"] == [(7 * e + t, 7 * e + t + 1) for e in range(4) for t in (0, 3)]


def test_probes_find_the_layer_that_encodes_the_label():
    """Synthetic 'layers': the task label is linearly encoded in layer 1's tokens only; the action only in
    layer 2's frame difference."""
    generator = torch.Generator().manual_seed(0)
    episodes = torch.arange(24).repeat_interleave(10)  # 24 episodes x 10 frames
    frames = torch.arange(10).repeat(24)
    tasks = episodes % 3
    actions = torch.randn(len(episodes), 2, generator=generator)
    noise = lambda: torch.randn(len(episodes), 4, 8, generator=generator)  # noqa: E731
    direction = torch.randn(3, 8, generator=generator) * 3
    layer_1 = noise() + direction[tasks][:, None]  # label in layer 1
    # layer 2: frame t + 1 carries a_t, so the pair (t, t + 1) determines it; frame 0 carries nothing
    carried = torch.zeros_like(actions)
    carried[1:] = actions[:-1] * (frames[1:, None] > 0)
    layer_2 = noise() * 0.1
    layer_2[..., :2] += carried[:, None] * 3
    mask = torch.ones(len(episodes), 4, dtype=torch.bool)
    test = episode_split(episodes, tasks, 0.25, seed=0)
    pairs = next_frame_pairs(episodes, frames)
    config = ProbeConfig(embed_dim=32, ffn_dim=32, semantic_epochs=15, dynamics_epochs=25, batch_size=32, lr=3e-3)
    accuracy = {
        n: semantic_probe(x, mask, tasks, test, config)["test_accuracy"] for n, x in ((1, layer_1), (2, layer_2))
    }
    mse = {
        n: dynamics_probe(x, mask, actions, pairs, test, config)["test_mse"] for n, x in ((1, layer_1), (2, layer_2))
    }
    assert accuracy[1] > 0.9 and accuracy[2] < 0.6, accuracy  # chance is 1/3
    assert mse[2] < 0.5 * mse[1], mse  # predicting the mean gives ~1 (unit-variance actions)


def test_parse_layers_and_bad_values():
    assert parse_layers("all", 2) == [0, 1, 2] and parse_layers("2,0", 2) == [0, 2]
    with pytest.raises(ValueError, match=r"`--layers` must lie in \[0, 2\]"):
        parse_layers("3", 2)
    with pytest.raises(ValueError, match=r"'all' or comma-separated integers. Got 'last'"):
        parse_layers("last", 2)
    with pytest.raises(ValueError, match=r"`test_fraction` must be in \(0, 1\)"):
        ProbeConfig(test_fraction=1.0)


@pytest.fixture(scope="module")
def probe_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    dataset = make_synthetic_dataset(
        make_synthetic_config(root / "data", num_episodes=6, tasks=("reach the red goal", "reach the blue goal"))
    )
    return (
        dataset,
        save_pi_checkpoint("vla_ext_pi05", dataset, root / "base"),
        save_pi_checkpoint("swol_pi05", dataset, root / "swol"),
    )


def test_cli_end_to_end_with_overlay_and_cache(probe_setup, tmp_path):
    dataset, base, swol = probe_setup
    args = [f"--policy.path={base}", f"--compare.path={swol}", f"--dataset.root={dataset.root}", "--layers=all",
            f"--output-dir={tmp_path}", "--semantic-epochs=2", "--dynamics-epochs=2", "--split=episode"]  # fmt: skip
    assert probe_main(args) == 0
    with open(tmp_path / "probes.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {r["checkpoint"] for r in rows} == {"policy_vla_ext_pi05", "compare_swol_pi05"}
    assert sorted({int(r["layer"]) for r in rows}) == [0, 1, 2]
    assert all(0 <= float(r["test_accuracy"]) <= 1 and float(r["test_mse"]) >= 0 for r in rows)
    assert (tmp_path / "probes.png").stat().st_size > 1000 and "| layer |" in (tmp_path / "probes.md").read_text()
    cache = tmp_path / "features_policy_vla_ext_pi05.safetensors"
    with safe_open(str(cache), "pt") as handle:
        assert handle.get_tensor("layer_1").shape[0] == dataset.meta.total_frames
        assert handle.get_tensor("layer_1").dtype == torch.float16
    stamp = cache.stat().st_mtime_ns
    assert probe_main(args) == 0 and cache.stat().st_mtime_ns == stamp  # reused, not recomputed

    assert probe_main([*args, "--frame-stride=3"]) == 0  # a new stride extracts again, only the frames it needs
    with safe_open(str(cache), "pt") as handle:
        frame_index = handle.get_tensor("frame_index")
    expected = torch.as_tensor(dataset.hf_dataset["frame_index"])
    assert torch.equal(frame_index, expected[expected % 3 <= 1])
    assert "frames t = 0, 3, 6, ..." in (tmp_path / "probes.md").read_text()
    with pytest.raises(SystemExit):
        probe_main([*args, "--frame-stride=0"])


@pytest.mark.slow
def test_console_script(probe_setup, tmp_path):
    dataset, base, _ = probe_setup
    output = run_cli([str(BIN / "lerobot-vla-probe"), f"--policy.path={base}", f"--dataset.root={dataset.root}",
                      "--layers=0,2", f"--output-dir={tmp_path}", "--semantic-epochs=1", "--dynamics-epochs=1",
                      "--split=episode"],
                     cwd=tmp_path)  # fmt: skip
    assert "# Layer-wise probes" in output and (tmp_path / "probes.png").exists()


def test_the_instruction_split_never_shows_an_instruction_on_both_sides():
    """The paper's protocol: test on paraphrases the probe never trained on; labels are tasks, not texts."""
    from lerobot_vla_ext.tools.probes import instruction_split

    episodes = [{"episode_index": i, "task": task, "instruction": i % 4}
                for i, task in enumerate(["push-v3", "reach-v3"] * 8)]  # fmt: skip
    frames = torch.tensor([e["episode_index"] for e in episodes for _ in range(3)])
    test, labels = instruction_split(frames, episodes)
    by_frame = [episodes[int(i)] for i in frames]
    seen = {(e["task"], e["instruction"]) for e, t in zip(by_frame, test, strict=True) if not t}
    held = {(e["task"], e["instruction"]) for e, t in zip(by_frame, test, strict=True) if t}
    assert held and seen and not seen & held  # no instruction of a task on both sides
    assert {task for task, _ in held} == {"push-v3", "reach-v3"}  # every task is tested
    assert labels.tolist() == [["push-v3", "reach-v3"].index(e["task"]) for e in by_frame]
    with pytest.raises(ValueError, match="--instructions-per-task"):
        instruction_split(frames, [{k: v for k, v in e.items() if k != "instruction"} for e in episodes])


def test_the_cli_defaults_to_the_instruction_split(probe_setup, tmp_path):
    dataset, base, _ = probe_setup  # one instruction per task: the default split refuses it, naming the fix
    args = [f"--policy.path={base}", f"--dataset.root={dataset.root}", f"--output-dir={tmp_path}"]
    assert probe_main(args) == 2


def test_cli_reads_a_hub_checkpoint_and_a_dataset_by_repo_id_from_a_config_file(probe_setup, tmp_path):
    """The user's path with hub artifacts: `--policy.path` a repo id (served from the hub cache, offline), the
    dataset by `--dataset.repo_id` alone (LeRobot's $HF_LEROBOT_HOME/<repo_id>), every flag from LeRobot's
    `--config_path`, one overridden on the command line."""
    import json
    import os
    import shutil

    from hub_fixtures import in_hub_cache

    dataset, base, _ = probe_setup
    in_hub_cache(base, tmp_path / "hub", "someone/tiny_pi05")
    shutil.copytree(dataset.root, tmp_path / "lerobot" / "someone" / "probe_data")
    config = {"policy": {"path": "someone/tiny_pi05"}, "dataset": {"repo_id": "someone/probe_data"},
              "layers": "0,2", "split": "episode", "semantic_epochs": 1, "dynamics_epochs": 1,
              "output_dir": str(tmp_path / "from_config")}  # fmt: skip
    (tmp_path / "probe.json").write_text(json.dumps(config))
    env = {**os.environ, "HF_HUB_CACHE": str(tmp_path / "hub"), "HF_LEROBOT_HOME": str(tmp_path / "lerobot"),
           "HF_HUB_OFFLINE": "1"}  # fmt: skip
    command = [str(BIN / "lerobot-vla-probe"), f"--config_path={tmp_path / 'probe.json'}", "--layers=0,1"]
    done = subprocess.run(command, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "from_config" / "probes.csv")))
    assert sorted({int(r["layer"]) for r in rows}) == [0, 1]  # the command line's layers, not the file's
    assert {r["checkpoint"] for r in rows} == {"policy_vla_ext_pi05"}
    assert "someone/probe_data" in (tmp_path / "from_config" / "probes.md").read_text()

    config["policy"]["path"] = "someone/not_cached"
    (tmp_path / "probe.json").write_text(json.dumps(config))
    done = subprocess.run(command, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    wanted = "`--policy.path` someone/not_cached: not a local folder, and the hub repo could not be read (the hub is"
    assert done.returncode == 2 and wanted in done.stderr
