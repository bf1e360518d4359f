"""lerobot-train (its own `main`, the console script's entry point) that also saves every rank's final weights.

    torchrun --nproc_per_node=2 tests/helpers/ddp_train.py OUT_DIR <lerobot-train flags>

LeRobot saves checkpoints from the main process only; to check that data-parallel ranks ended with equal
weights, this records the policy each rank trains (the `policy` that `update_policy` receives, unwrapped) and
writes `OUT_DIR/rank<R>.safetensors` plus `OUT_DIR/rank<R>.json` (world size, backend) after training.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import lerobot.scripts.lerobot_train as lerobot_train
from safetensors.torch import save_file

trained: dict = {}
update_policy = lerobot_train.update_policy


def recording_update_policy(train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, **kwargs):
    trained["policy"] = accelerator.unwrap_model(policy)
    trained["info"] = {
        "rank": accelerator.process_index,
        "world_size": accelerator.num_processes,
        "backend": accelerator.state.backend,
        "distributed_type": str(accelerator.distributed_type),
    }
    return update_policy(train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator=accelerator, **kwargs)


if __name__ == "__main__":
    out = Path(sys.argv.pop(1))
    lerobot_train.update_policy = recording_update_policy
    lerobot_train.main()  # parses the remaining sys.argv like the lerobot-train console script
    rank = trained["info"]["rank"]  # read during training: end_training() has destroyed the process group
    state = {name: tensor.detach().contiguous() for name, tensor in trained["policy"].state_dict().items()}
    save_file(state, out / f"rank{rank}.safetensors")
    (out / f"rank{rank}.json").write_text(json.dumps(trained["info"]))
