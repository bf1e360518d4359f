"""lerobot-vla-replay: the open-loop error is measured against the right future actions, in action units."""

import json
import subprocess

import pytest
import torch
from conftest import BIN, make_synthetic_config, save_pi_checkpoint

from lerobot_vla_ext.cli import open_dataset
from lerobot_vla_ext.data import make_synthetic_dataset
from lerobot_vla_ext.tools.loading import load_checkpoint
from lerobot_vla_ext.tools.replay import main as replay_main
from lerobot_vla_ext.tools.replay import parse_episodes, replay


@pytest.fixture(scope="module")
def replay_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    dataset = make_synthetic_dataset(make_synthetic_config(root / "data", num_episodes=4))
    return (
        dataset,
        save_pi_checkpoint("vla_ext_pi05", dataset, root / "base"),
        save_pi_checkpoint("vla_ext_pi05", dataset, root / "other", seed=1),
    )


def _valid_steps(dataset, chunk: int) -> int:
    """(frame, step) pairs whose step lies inside the episode: sum over frames t of min(chunk, length - t)."""
    lengths = torch.bincount(torch.as_tensor(dataset.hf_dataset["episode_index"]))
    return int(sum(min(chunk, int(length) - t) for length in lengths for t in range(int(length))))


@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_the_error_is_against_the_datas_next_actions_in_action_units(replay_setup, monkeypatch, offset):
    """A policy that predicts the (normalized) data chunk it is shown, shifted by `offset`: at 0 every error is 0
    after unnormalizing; at 0.5 the error is a constant per dimension, so MAE = bias > 0 at every chunk step.
    Steps past an episode's end are not counted."""
    dataset, base, _ = replay_setup
    config, policy, pre, post = load_checkpoint(base)
    monkeypatch.setattr(type(policy), "predict_action_chunk", lambda self, batch: batch["action"] + offset)
    data = open_dataset(None, dataset.root, policy_config=config)
    result = replay(policy, pre, post, data, list(range(len(data))), batch_size=5, seed=0)
    assert result["frames"] == len(data)
    assert result["samples"] == _valid_steps(data, config.chunk_size) < len(data) * config.chunk_size
    mae, bias = torch.tensor(result["chunk_mae"]), torch.tensor(result["chunk_bias"])
    if offset == 0:
        assert mae.max() < 1e-5 and bias.abs().max() < 1e-5
    else:
        assert (bias > 1e-3).all()  # 0.5 in normalized units, scaled back by each dimension's own spread
        torch.testing.assert_close(mae, bias, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(torch.tensor(result["first_action_mae"]), mae, rtol=1e-4, atol=1e-6)
        assert torch.tensor(result["step_mae"]).std() < 1e-4 * mae.mean()
    # the data's scale: |a_{t+k}| over the same (frame, step) pairs, each future action of the frame's own episode
    actions = torch.stack(list(data.hf_dataset["action"]))
    episodes = torch.as_tensor(data.hf_dataset["episode_index"])
    future = [actions[i + k].abs() for i in range(len(data)) for k in range(config.chunk_size)
              if i + k < len(data) and episodes[i + k] == episodes[i]]  # fmt: skip
    torch.testing.assert_close(torch.tensor(result["data_mean_abs"]), torch.stack(future).mean(0))


def test_cli_compares_two_checkpoints_on_chosen_episodes_reproducibly(replay_setup, tmp_path):
    dataset, base, other = replay_setup
    args = [f"--policy.path={base}", f"--compare.path={other}", f"--dataset.root={dataset.root}", "--episodes=1,2",
            "--batch-size=4", f"--output={tmp_path / 'replay.json'}"]  # fmt: skip
    assert replay_main(args) == 0
    first = json.loads((tmp_path / "replay.json").read_text())
    assert set(first) == {str(base), str(other)}
    episodes = torch.as_tensor(dataset.hf_dataset["episode_index"])
    assert all(r["frames"] == int(((episodes == 1) | (episodes == 2)).sum()) for r in first.values())
    values = [v for r in first.values() for key in ("chunk_mae", "first_action_mae") for v in r[key]]
    assert all(0 < v < float("inf") for v in values)  # an untrained policy is wrong, by a finite amount
    assert first[str(base)]["chunk_mae"] != first[str(other)]["chunk_mae"]
    assert replay_main(args) == 0 and json.loads((tmp_path / "replay.json").read_text()) == first  # seeded


def test_bad_episodes_and_a_folder_as_output_are_refused_naming_the_flag(replay_setup, tmp_path, capsys):
    dataset, base, _ = replay_setup
    assert parse_episodes(None, 4) is None and parse_episodes("3,1", 4) == [1, 3]
    with pytest.raises(ValueError, match=r"`--episodes` must lie in \[0, 3\] \(the dataset has 4\). Got '4'"):
        parse_episodes("4", 4)
    with pytest.raises(ValueError, match="comma-separated episode indices. Got 'first'"):
        parse_episodes("first", 4)
    assert replay_main([f"--policy.path={base}", f"--dataset.root={dataset.root}", "--episodes=9"]) == 2
    assert "`--episodes` must lie in [0, 3]" in capsys.readouterr().err
    assert replay_main([f"--policy.path={base}", f"--dataset.root={dataset.root}", f"--output={tmp_path}"]) == 2
    assert f"`--output` {tmp_path} is a folder" in capsys.readouterr().err


def test_console_script_is_installed():
    done = subprocess.run([str(BIN / "lerobot-vla-replay"), "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "--compare.path" in done.stdout
