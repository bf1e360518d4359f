"""Mixed precision and compilation: `--accelerator.mixed_precision=bf16` trains every type, the methods' own
arithmetic (GateFlow's sliced W and sort, tests/test_gateflow.py; SWOL's loss, here) stays float32 under
autocast, and pi0.5's `--policy.compile_model` trains GF-VLA."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import MVP_TINY, PI_TINY_FLAGS

from lerobot_vla_ext.methods.swol import swol_loss

HELPERS = Path(__file__).parent / "helpers"


def test_swol_loss_is_float32_under_bfloat16_autocast():
    """Under autocast the predictor's matmuls run in bf16 and hand the loss bf16 tokens; eq. 4's squared
    differences and means are taken in float32 (a bf16 sum of 64 squares keeps 3 significant digits)."""
    torch.manual_seed(0)
    prediction, target = torch.randn(2, 5, 64).bfloat16(), torch.randn(2, 5, 64).bfloat16()
    tokens, samples = torch.ones(2, 5, dtype=torch.bool), torch.ones(2, dtype=torch.bool)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        per_sample, mean = swol_loss(prediction, target, tokens, samples)
    exact = (prediction.double() - target.double()).square().sum(-1).mean(-1)
    assert per_sample.dtype == mean.dtype == torch.float32
    torch.testing.assert_close(per_sample.double(), exact, rtol=1e-6, atol=0)
    in_bf16 = (prediction - target).square().sum(-1).mean(-1)  # what it would be without the float32 upcast
    assert not torch.allclose(in_bf16.double(), exact, rtol=1e-6, atol=0)


def _runs(tmp_path: Path, dataset, fast_tokenizer: Path) -> dict[str, list[str]]:
    from test_oft import TINY_FLAGS as OFT_TINY_FLAGS
    from test_pi0fast import CHUNK as FAST_CHUNK

    swol = ["--policy.swol_target_layer=1"]
    fast = [f for f in PI_TINY_FLAGS if not f.startswith(("--policy.action_expert_size", "--policy.text_tokenizer_name",
                                                           "--policy.num_inference_steps", "--policy.chunk_size",
                                                           "--policy.n_action_steps"))]  # fmt: skip
    fast += ["--policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer-fast", f"--policy.chunk_size={FAST_CHUNK}",
             f"--policy.action_tokenizer_name={fast_tokenizer}", f"--policy.n_action_steps={FAST_CHUNK}",
             "--policy.max_action_tokens=40", "--policy.max_decoding_steps=30"]  # fmt: skip
    flags = {
        "vla_ext_pi0": PI_TINY_FLAGS, "vla_ext_pi05": PI_TINY_FLAGS, "gf_vla": PI_TINY_FLAGS,
        "swol_pi0": [*PI_TINY_FLAGS, *swol], "swol_pi05": [*PI_TINY_FLAGS, *swol],
        "vla_ext_pi0fast": fast, "swol_pi0fast": [*fast, *swol],
        "vla_ext_oft": OFT_TINY_FLAGS, "swol_oft": [*OFT_TINY_FLAGS, *swol],
        "mvp": [f for f in MVP_TINY if f != "--policy.type=mvp"],
    }  # fmt: skip
    common = ["--dataset.repo_id=local/metaworld", f"--dataset.root={dataset.root}", "--steps=2", "--batch_size=2",
              "--num_workers=0", "--save_freq=2", "--log_freq=1", "--trackio.enable=false",
              "--accelerator.mixed_precision=bf16"]  # fmt: skip
    return {
        name: [f"--policy.type={name}", *f, *common, f"--output_dir={tmp_path / name}"] for name, f in flags.items()
    }


@pytest.mark.slow
def test_bf16_mixed_precision_trains_every_type(metaworld_dataset, tmp_path):
    """Two steps of every type through lerobot-train's own entry point (one interpreter for all ten): each
    forward runs under bf16 autocast and every loss, the methods' included, is finite."""
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main as fit_fast

    fast_tokenizer = tmp_path / "fast"
    assert fit_fast([f"--dataset.root={metaworld_dataset.root}", "--chunk_size=5", "--vocab_size=512",
                     f"--output_dir={fast_tokenizer}"]) == 0  # fmt: skip
    runs = _runs(tmp_path, metaworld_dataset, fast_tokenizer)
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    done = subprocess.run([sys.executable, str(HELPERS / "train_each.py"), str(tmp_path / "out.json"),
                           str(tmp_path / "runs.json")], capture_output=True, text=True, timeout=1500)  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    results = json.loads((tmp_path / "out.json").read_text())
    assert set(results) == set(runs)
    for name, steps in results.items():
        method = "gateflow/wasserstein" if name == "gf_vla" else "swol_loss" if name.startswith("swol_") else None
        assert len(steps) == 2, name
        for step in steps:
            assert step["autocast"] and step["autocast_dtype"] == "torch.bfloat16", (name, step)
            assert isinstance(step["loss"], float) and math.isfinite(step["loss"]), (name, step)
            assert method is None or math.isfinite(step["metrics"][method]), (name, step)


@pytest.mark.slow
def test_compiled_gf_vla_trains_with_and_without_gradient_checkpointing(metaworld_dataset, tmp_path):
    """`--policy.compile_model=true` (pi0.5's torch.compile of the model's forward and sampler, inductor on this
    CPU) trains GF-VLA with and without gradient checkpointing, the gate in the compiled forward. The mode is
    `default`: pi0.5's default `max-autotune` benchmarks kernel variants, which on a CPU takes far longer."""
    common = ["--policy.type=gf_vla", *PI_TINY_FLAGS, "--dataset.repo_id=local/metaworld",
              f"--dataset.root={metaworld_dataset.root}", "--steps=2", "--batch_size=2", "--num_workers=0",
              "--save_freq=2", "--log_freq=1", "--trackio.enable=false", "--policy.compile_model=true",
              "--policy.compile_mode=default"]  # fmt: skip
    runs = {f"checkpointing={gc}": [*common, f"--policy.gradient_checkpointing={gc}", f"--output_dir={tmp_path / gc}"]
            for gc in ("false", "true")}  # fmt: skip
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    done = subprocess.run([sys.executable, str(HELPERS / "train_each.py"), str(tmp_path / "out.json"),
                           str(tmp_path / "runs.json")], capture_output=True, text=True, timeout=1500)  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    results = json.loads((tmp_path / "out.json").read_text())
    for name, steps in results.items():
        assert len(steps) == 2 and all(math.isfinite(s["loss"]) for s in steps), (name, steps)
        assert all(math.isfinite(s["metrics"]["gateflow/wasserstein"]) for s in steps), (name, steps)
    saved = json.loads((tmp_path / "true" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["compile_model"] and saved["gradient_checkpointing"]
