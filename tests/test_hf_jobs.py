"""HF Jobs (`lerobot-train ... --job.target=<flavor> --job.image=<image>`), offline: the config LeRobot stages for
the pod, and the image recipe's install.

The pod runs `lerobot-train --config_path=<the staged train_config.json>` in `--job.image`; LeRobot's stock image
has no plugin, hence docker/Dockerfile.hf-jobs. What can run here: LeRobot's own `build_remote_config_file` for
each of our types, then that file through `lerobot-train` for 2 steps (the dataset root given back, the push
turned off: the pod would download the dataset by repo id and push the model), and the Dockerfile's pip
requirements resolved against the package index in a fresh venv.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import BIN, make_synthetic_config
from test_configs import CONFIGS

ROOT = Path(__file__).resolve().parents[1]
HELPERS = Path(__file__).parent / "helpers"
TINY = {p.stem: p for p in CONFIGS if p.stem.endswith(("_tiny_cpu", "_cpu")) and not p.stem.startswith("act_")}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from lerobot_vla_ext.data import make_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic"
    return make_synthetic_dataset(make_synthetic_config(root, image_height=32, image_width=32, min_length=12,
                                                        max_length=14, action_layout="xyz_gripper"))  # fmt: skip


def _pod_config(preset: Path, out: Path, extra: list[str]) -> Path:
    """What `lerobot-train --config_path=<preset> --job.target=a10g-large ...` stages for the pod (submit_to_hf:
    validate, then LeRobot's `build_remote_config_file`)."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.jobs.hf import build_remote_config_file

    cfg = draccus.parse(config_class=TrainPipelineConfig, config_path=str(preset),
                        args=["--dataset.repo_id=someone/synthetic", "--job.target=a10g-large",
                              "--job.image=docker.io/someone/lerobot-vla-ext:0.2.0", *extra])  # fmt: skip
    cfg.policy.repo_id = f"someone/{cfg.policy.type}_2026-12-24_00-00-00"  # as submit_to_hf names it
    cfg.policy.push_to_hub = True
    cfg.validate()
    return build_remote_config_file(cfg, cfg.policy.repo_id, out / "train_config.json", tags=["lerobot"])


@pytest.mark.slow
def test_the_config_staged_for_the_pod_trains_each_type(dataset, tmp_path):
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main as fit_fast

    runs, staged = {}, {}
    for name, preset in sorted(TINY.items()):
        extra = []
        if "pi0fast" in name:  # FAST is fitted on the data (the pod would read it from the hub)
            chunk = json.loads(preset.read_text())["policy"].get("chunk_size", 10)
            folder = tmp_path / f"fast{chunk}"
            if not folder.exists():
                assert fit_fast([f"--dataset.root={dataset.root}", f"--chunk_size={chunk}", "--vocab_size=256",
                                 f"--output_dir={folder}"]) == 0  # fmt: skip
            extra = [f"--policy.action_tokenizer_name={folder}"]
        pod = _pod_config(preset, tmp_path / name, extra)
        staged[name] = json.loads(pod.read_text())
        runs[name] = [f"--config_path={pod}", f"--dataset.root={dataset.root}", "--policy.push_to_hub=false",
                      "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1",
                      "--trackio.enable=false", f"--output_dir={tmp_path / name / 'train'}"]  # fmt: skip
    for name, config in staged.items():  # what the pod gets: its own device, the hub dataset, the push target
        assert config["policy"]["device"] is None and config["dataset"]["root"] is None, name
        assert config["policy"]["push_to_hub"] is True and config["policy"]["repo_id"].startswith("someone/"), name
        assert "job" not in config, name
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    done = subprocess.run([sys.executable, str(HELPERS / "train_each.py"), str(tmp_path / "steps.json"),
                           str(tmp_path / "runs.json")], capture_output=True, text=True, cwd=tmp_path,
                          timeout=1500)  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    steps = json.loads((tmp_path / "steps.json").read_text())
    assert sorted(steps) == sorted(TINY) and all(len(steps[name]) == 2 for name in steps), steps
    for name in TINY:
        saved = tmp_path / name / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json"
        assert json.loads(saved.read_text())["type"] == staged[name]["policy"]["type"]


def _install_requirements() -> tuple[list[str], str]:
    """The Dockerfile's pip requirements between its install markers, and its wheel file name."""
    text = (ROOT / "docker" / "Dockerfile.hf-jobs").read_text()
    block = text.split("# install:start", 1)[1].split("# install:end", 1)[0]
    wheel = re.search(r"ARG WHEEL=(\S+)", text).group(1)
    requirements = re.findall(r'"([^"]+)"', block.split("pip install", 1)[1].split("&&", 1)[0])
    return [r.replace("/tmp/${WHEEL}", "{wheel}") for r in requirements], wheel


def test_the_image_recipe_installs_this_release_with_the_extras_a_job_needs():
    import tomllib

    requirements, wheel = _install_requirements()
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert wheel == f"lerobot_policy_vla_ext-{version}-py3-none-any.whl"
    assert requirements == ["lerobot[training,pi]==0.7.1", "{wheel}[mvp,oft]"]
    text = (ROOT / "docker" / "Dockerfile.hf-jobs").read_text()
    assert re.search(r"^FROM \$\{LEROBOT_IMAGE\}$", text, re.M) and "cr.hf.co/lerobot/lerobot-images" in text


@pytest.mark.slow
def test_the_image_recipe_resolves_in_a_fresh_venv(tmp_path):
    """pip resolves the Dockerfile's requirements, with the wheel built from this checkout, into an empty venv
    (`--dry-run`: the resolution the image build does, without downloading several GB of CUDA wheels)."""
    from test_packaging import _build

    requirements, _ = _install_requirements()
    wheel = _build("wheel", tmp_path / "dist")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    report = tmp_path / "report.json"
    done = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--dry-run", "--quiet",
                           f"--report={report}", *[r.format(wheel=wheel) for r in requirements]],
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    from packaging.utils import canonicalize_name

    resolved = {canonicalize_name(item["metadata"]["name"]): item["metadata"]["version"]
                for item in json.loads(report.read_text())["install"]}  # fmt: skip
    assert resolved["lerobot"] == "0.7.1" and resolved["lerobot-policy-vla-ext"] == "0.2.0"
    assert {"peft", "diffusers", "transformers", "accelerate"} <= set(resolved)  # the oft, mvp, pi, training extras


def test_the_pod_runs_one_process():
    """What docs/multi_gpu.md says of HF Jobs: LeRobot's pod command is one `lerobot-train`, not a launcher."""
    import inspect

    from lerobot.jobs import hf

    source = inspect.getsource(hf.submit_to_hf)
    assert 'command = ["lerobot-train", f"--config_path={config_repo_id}"]' in source
    assert "torchrun" not in inspect.getsource(hf)
    assert (BIN / "lerobot-train").exists()
