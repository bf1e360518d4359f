"""Data parallelism: GateFlow's cross-rank gate (2 gloo ranks), 2-process lerobot-train under torchrun (LeRobot 0.7's
launcher) on one node and on two (localhost) nodes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import BIN, MVP_TINY, PI_TINY_FLAGS, make_pi_config, run_cli
from safetensors.torch import load_file

HELPERS = Path(__file__).parent / "helpers"
sys.path.insert(0, str(HELPERS))
from gateflow_ranks import SPLIT, make_problem, run  # noqa: E402


def _rank_results(tmp_path: Path, gather: bool) -> list[dict[str, torch.Tensor]]:
    out = tmp_path / ("gather" if gather else "local")
    subprocess.run([sys.executable, str(HELPERS / "gateflow_ranks.py"), str(out), str(int(gather))], check=True)
    return [load_file(out / f"rank{rank}.safetensors") for rank in range(2)]


def test_gate_across_ranks_equals_one_process_on_the_global_batch(tmp_path):
    ranks = _rank_results(tmp_path, gather=True)
    gateflow, inputs, readout = make_problem()
    w, loss = run(gateflow, inputs, readout, slice(None), draw_seed=100)  # rank 0's draws, the whole batch
    loss.backward()
    for result in ranks:
        torch.testing.assert_close(result["wasserstein"], w.reshape(1))
    # The global loss is the sum of the ranks' losses, so its gradient is the sum of the ranks' gradients
    # (DDP then averages them, as for any loss term).
    for name, parameter in gateflow.named_parameters():
        torch.testing.assert_close(ranks[0][f"grad.{name}"] + ranks[1][f"grad.{name}"], parameter.grad)
    assert parameter.grad.abs().sum() > 0


def test_gate_is_per_rank_by_default(tmp_path):
    ranks = _rank_results(tmp_path, gather=False)
    starts = [0, SPLIT[0]]
    for rank, result in enumerate(ranks):
        gateflow, inputs, readout = make_problem()
        w, _ = run(gateflow, inputs, readout, slice(starts[rank], starts[rank] + SPLIT[rank]), draw_seed=100 + rank)
        torch.testing.assert_close(result["wasserstein"], w.reshape(1))
    assert not torch.allclose(ranks[0]["wasserstein"], ranks[1]["wasserstein"])


def test_gate_across_ranks_needs_batch_scope():
    from lerobot_vla_ext.checks import ConfigError
    from lerobot_vla_ext.methods.gateflow import GateFlow

    with pytest.raises(ValueError, match="gate_scope='sample'"):
        GateFlow(model_dim=8, action_dim=4, gate_scope="sample", gather_ranks=True)
    with pytest.raises(ConfigError, match="`--policy.gate_across_ranks=true` needs `--policy.gate_scope=batch`"):
        make_pi_config("gf_vla", gate_scope="sample", gate_across_ranks=True)


# lerobot-train under torchrun, LeRobot 0.7's launcher (`accelerate launch` only sets the same rendezvous variables;
# LeRobot refuses accelerate's configuring ones). Two CPU processes: accelerate runs them as MULTI_CPU over gloo.
DDP_POLICIES = {
    "gf_vla": ["--policy.gate_across_ranks=true", "--policy.refinement_warmup_steps=0"],
    "swol_pi05": ["--policy.swol_target_layer=1"],
    "mvp": [],
}


def _train_flags(policy_type: str, dataset, output_dir: Path) -> list[str]:
    flags = [f"--policy.type={policy_type}", *PI_TINY_FLAGS] if policy_type != "mvp" else MVP_TINY
    return [*flags, *DDP_POLICIES[policy_type], "--dataset.repo_id=local/metaworld", f"--dataset.root={dataset.root}",
            "--steps=3", "--batch_size=2", "--num_workers=0", "--save_freq=3", "--log_freq=1",
            "--trackio.enable=false", f"--output_dir={output_dir}"]  # fmt: skip


def _equal_ranks_and_checkpoint(dump: Path, output_dir: Path) -> None:
    """Both ranks over gloo in one world of 2, bit-identical weights, rank 0's being what lerobot-train saved."""
    infos = [json.loads((dump / f"rank{rank}.json").read_text()) for rank in range(2)]
    assert [(info["rank"], info["world_size"], info["backend"]) for info in infos] == [(0, 2, "gloo"), (1, 2, "gloo")]
    weights = [load_file(dump / f"rank{rank}.safetensors") for rank in range(2)]
    saved = load_file(output_dir / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert weights[0].keys() == weights[1].keys()
    for name, tensor in weights[0].items():
        torch.testing.assert_close(weights[1][name], tensor, rtol=0, atol=0, msg=f"ranks differ in {name}")
    for name, tensor in saved.items():  # what rank 0 trained is what lerobot-train saved
        torch.testing.assert_close(weights[0][name], tensor, rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", sorted(DDP_POLICIES))
def test_two_process_lerobot_train_ends_with_equal_weights(metaworld_dataset, tmp_path, policy_type):
    dump, output_dir = tmp_path / "ranks", tmp_path / "train"
    dump.mkdir()
    output = run_cli([str(BIN / "torchrun"), "--nproc_per_node=2", str(HELPERS / "ddp_train.py"), str(dump),
                      *_train_flags(policy_type, metaworld_dataset, output_dir)], cwd=tmp_path)  # fmt: skip
    assert "Effective batch size: 2 x 2 dp workers x 1 grad accum = 4" in output
    _equal_ranks_and_checkpoint(dump, output_dir)


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_two_node_torchrun_on_localhost_trains_one_world(metaworld_dataset, tmp_path):
    """`torchrun --nnodes=2 --node_rank=0|1 --rdzv_endpoint=...`, one process per node, as on two machines (the
    SLURM form in docs/multi_gpu.md starts the same command on each node)."""
    dump, output_dir = tmp_path / "ranks", tmp_path / "train"
    dump.mkdir()
    endpoint = f"127.0.0.1:{_free_port()}"
    nodes = [
        subprocess.Popen(
            [str(BIN / "torchrun"), "--nnodes=2", f"--node_rank={node}", "--nproc_per_node=1", "--rdzv_backend=c10d",
             f"--rdzv_endpoint={endpoint}", "--rdzv_id=vla_ext_two_nodes", str(HELPERS / "ddp_train.py"), str(dump),
             *_train_flags("mvp", metaworld_dataset, output_dir)],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        for node in range(2)
    ]
    outputs = [node.communicate(timeout=600)[0] for node in nodes]
    assert [node.returncode for node in nodes] == [0, 0], "\n".join(output[-3000:] for output in outputs)
    assert any("Effective batch size: 2 x 2 dp workers x 1 grad accum = 4" in output for output in outputs)
    _equal_ranks_and_checkpoint(dump, output_dir)
