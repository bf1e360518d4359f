"""The GPU script's path, walked on this CPU at tiny sizes (the measurement itself needs a CUDA GPU)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "gpu_types.py"


@pytest.mark.slow
def test_gpu_script_measures_every_type_and_its_ratio_to_the_base(tmp_path):
    out = tmp_path / "gpu.json"
    command = [sys.executable, str(SCRIPT), "--size=tiny", "--device=cpu", "--steps=1", "--calls=1", "--batch-size=2",
               f"--output={out}"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    report = json.loads(out.read_text())
    assert list(report["types"]) == ["vla_ext_pi0", "swol_pi0", "vla_ext_pi05", "gf_vla", "swol_pi05",
                                     "vla_ext_pi0fast", "swol_pi0fast", "vla_ext_oft", "swol_oft", "mvp"]  # fmt: skip
    for name, result in report["types"].items():
        assert result["trainable"] > 0 and math.isfinite(result["train_step_s"]) and result["chunk_s"] > 0, name
    for name in ("gf_vla", "swol_pi05", "swol_pi0", "swol_pi0fast", "swol_oft"):
        result = report["types"][name]
        assert result["train_step_ratio"] > 0 and result["chunk_ratio"] > 0, name
    assert "train_step_ratio" not in report["types"]["vla_ext_pi05"]


@pytest.mark.slow
def test_gpu_script_sharded_over_two_ranks(tmp_path):
    """The `--sharded` variant for a multi-GPU machine (torchrun, FSDP2 as lerobot-train shards), walked over two
    gloo ranks at tiny size: each type trains and plans sharded, rank 0 writes the report."""
    out = tmp_path / "sharded.json"
    torchrun = Path(sys.executable).parent / "torchrun"
    command = [str(torchrun), "--nproc_per_node=2", str(SCRIPT), "--sharded", "--size=tiny", "--device=cpu",
               "--types=vla_ext_pi05,gf_vla,vla_ext_oft,mvp", "--steps=1", "--calls=1", "--batch-size=2",
               f"--output={out}"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    report = json.loads(out.read_text())
    assert (report["sharded"], report["world_size"]) == (True, 2)
    assert list(report["types"]) == ["vla_ext_pi05", "gf_vla", "vla_ext_oft", "mvp"]
    for name, result in report["types"].items():
        assert result["trainable"] > 0 and math.isfinite(result["train_step_s"]) and result["chunk_s"] > 0, name
    assert report["types"]["gf_vla"]["train_step_ratio"] > 0
    alone = subprocess.run([sys.executable, str(SCRIPT), "--sharded", "--device=cpu", f"--output={tmp_path / 'x'}"],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    assert alone.returncode == 2 and "--sharded: launch with torchrun" in alone.stderr


def test_gpu_script_refuses_a_missing_gpu_and_unknown_types(tmp_path):
    import torch

    bad = subprocess.run([sys.executable, str(SCRIPT), "--types=gf_vla,pi9", f"--output={tmp_path / 'x.json'}",
                          "--device=cpu"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "--types: unknown ['pi9']" in bad.stderr
    if not torch.cuda.is_available():
        none = subprocess.run([sys.executable, str(SCRIPT), f"--output={tmp_path / 'x.json'}"], capture_output=True,
                              text=True, timeout=120)  # fmt: skip
        assert none.returncode == 2 and "--device=cuda: no CUDA device here" in none.stderr
    assert not (tmp_path / "x.json").exists()


def test_a_ratio_is_within_noise_only_when_its_rounds_reach_across_one(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPT.parent))
    from _common import interleaved, ratio_cell, round_ratios

    base, faster_once, slower = [10.0, 10.0, 10.0], [10.5, 9.8, 10.4], [11.0, 12.0, 11.5]
    assert round_ratios(slower, base) == [1.1, 1.2, 1.15]
    assert ratio_cell(slower, base) == "1.150 (1.100-1.200)"
    assert ratio_cell(faster_once, base) == "1.040 (0.980-1.050), within noise"
    assert ratio_cell(base, base) == "1 (reference)"
    calls = []
    rounds = interleaved({"a": "a", "b": "b"}, lambda case: calls.append(case) or float(len(calls)), 3)
    assert sorted(calls[:2]) == ["a", "b"] and len(calls) == 8  # one untimed warm-up call per case, then 3 rounds
    assert sorted(rounds["a"] + rounds["b"]) == [3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
