"""Every console script as a user runs it: the installed entry point in a subprocess (a test calling `main`
in-process has the plugin imported already, which hid `lerobot-vla-attention`'s missing import)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from conftest import BIN, make_synthetic_config, run_cli, save_checkpoint, save_pi_checkpoint
from conftest import MVP_TINY_OPTIONS as MVP

ROOT = Path(__file__).parents[1]
SCRIPTS = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A synthetic dataset and untrained tiny checkpoints of three families on it (pi0.5, GF-VLA, MVP)."""
    import lerobot_policy_vla_ext  # noqa: F401  (registers the types)
    from lerobot.policies.factory import make_policy_config

    from lerobot_vla_ext.data import make_synthetic_dataset

    root = tmp_path_factory.mktemp("scripts")
    dataset = make_synthetic_dataset(make_synthetic_config(root / "data", num_episodes=3, min_length=8, max_length=10))
    mvp = make_policy_config("mvp", **MVP, action_layout="xyz_rotvec_gripper")
    return dataset, {
        "vla_ext_pi05": save_pi_checkpoint("vla_ext_pi05", dataset, root / "pi05"),
        "gf_vla": save_pi_checkpoint("gf_vla", dataset, root / "gf_vla"),
        "mvp": save_checkpoint(mvp, dataset, root / "mvp"),
    }


HELP_IMPORTS = """import runpy, sys
sys.argv = [sys.argv[1], "--help"] + sys.argv[2:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit:
    pass
print("IMPORTED", sorted(name for name in sys.modules if name.split(".")[0] in {"torch", "transformers", "mujoco",
      "metaworld"} or name.startswith(("lerobot.policies", "lerobot.envs"))))
"""


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_console_script_answers_help_from_a_shell_without_importing_torch(script):
    """`--help` reads no model, simulator or torch (what made it take 10-37 s): the installed script, run as
    `python <script> --help`, ends with none of them imported (the timings are in the README, not asserted)."""
    arguments = ["metaworld"] if script == "lerobot-vla-data" else []
    output = run_cli([str(BIN / "python"), "-c", HELP_IMPORTS, str(BIN / script), *arguments], cwd=ROOT)
    assert "usage:" in output.lower(), output[-1000:]
    imported = [line for line in output.splitlines() if line.startswith("IMPORTED ")]
    assert imported == ["IMPORTED []"], imported


def test_attention_runs_from_a_shell_on_an_mvp_checkpoint(checkpoints, tmp_path):
    dataset, paths = checkpoints
    out = tmp_path / "attention.json"
    run_cli([str(BIN / "lerobot-vla-attention"), f"--policy.path={paths['mvp']}", f"--dataset.root={dataset.root}",
             "--num-samples=4", f"--output={out}"], cwd=tmp_path)  # fmt: skip
    shares = json.loads(out.read_text())[str(paths["mvp"])]
    assert set(shares) == {"current frame", "past frames", "past actions", "language"}, shares
    assert 0 < sum(shares.values()) <= 1 + 1e-5 and shares["past frames"] > 0, shares  # the rest: itself


@pytest.mark.parametrize("family", ["vla_ext_pi05", "gf_vla", "mvp"])
def test_replay_runs_from_a_shell_on_every_family(checkpoints, tmp_path, family):
    dataset, paths = checkpoints
    out = tmp_path / "replay.json"
    run_cli([str(BIN / "lerobot-vla-replay"), f"--policy.path={paths[family]}", f"--dataset.root={dataset.root}",
             "--episodes=0", "--batch-size=4", f"--output={out}"], cwd=tmp_path)  # fmt: skip
    result = json.loads(out.read_text())[str(paths[family])]
    assert result["frames"] > 0 and all(0 < v < float("inf") for v in result["chunk_mae"]), result


def test_configs_and_fast_tokenizer_run_from_a_shell(checkpoints, tmp_path):
    dataset, _ = checkpoints
    listed = run_cli([str(BIN / "lerobot-vla-configs")], cwd=tmp_path)
    assert "gf_vla_tiny_cpu" in listed
    path = run_cli([str(BIN / "lerobot-vla-configs"), "gf_vla_tiny_cpu"], cwd=tmp_path).strip().splitlines()[-1]
    assert json.loads(Path(path).read_text())["policy"]["type"] == "gf_vla"
    described = run_cli([str(BIN / "lerobot-vla-configs"), "--describe"], cwd=tmp_path).strip().splitlines()
    from lerobot_vla_ext.tools.train_configs import config_names

    assert [line.split()[0] for line in described] == config_names()
    assert all(len(line.split()) > 3 for line in described)  # a description for every config
    authors = [line for line in described if line.startswith("gf_vla_authors_reading.json")]
    assert "authors' released code" in authors[0]
    folder = tmp_path / "fast"
    run_cli([str(BIN / "lerobot-vla-fast-tokenizer"), f"--dataset.root={dataset.root}", "--chunk_size=4",
             "--vocab_size=256", f"--output_dir={folder}"], cwd=tmp_path)  # fmt: skip
    assert (folder / "tokenizer.json").is_file() or any(folder.iterdir())


def test_the_list_of_scripts_is_the_installed_one():
    installed = {p.name for p in BIN.glob("lerobot-vla-*")}
    assert set(SCRIPTS) <= installed, set(SCRIPTS) - installed
