"""lerobot-train (its own `main`) once per policy type in one process, recording what each step ran under.

    python tests/helpers/train_each.py OUT.json RUNS.json

RUNS.json maps a name to the lerobot-train flags of that run. For every optimizer step this records the loss,
the policy's logged metrics and whether the policy's forward ran under CPU autocast, and in which dtype; the
runs share one interpreter so that the imports are paid once (each run is still LeRobot's own entry point).
OUT.params.json gets, per run, the names of the tensors trainable at its first step and of those its steps
changed.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import lerobot.scripts.lerobot_train as lerobot_train
import torch

steps: list[dict] = []
update_policy = lerobot_train.update_policy
trained: dict = {}  # the run's model and its trainable tensors before the first step


def recording_update_policy(train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, **kwargs):
    seen = {}
    model = accelerator.unwrap_model(policy)
    if not steps:
        trained["model"] = model
        trained["before"] = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    forward = model.forward

    def watched(*args, **kw):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["autocast_dtype"] = str(torch.get_autocast_dtype("cpu"))
        return forward(*args, **kw)

    model.forward = watched
    try:
        train_metrics, output = update_policy(train_metrics, policy, batch, optimizer, grad_clip_norm,
                                              accelerator=accelerator, **kwargs)  # fmt: skip
    finally:
        del model.forward  # the class's forward again
    loss = float(train_metrics.loss.val)
    numbers = {k: float(v) for k, v in (output or {}).items() if isinstance(v, (int, float))}
    steps.append({**seen, "loss": loss if math.isfinite(loss) else str(loss), "metrics": numbers})
    return train_metrics, output


if __name__ == "__main__":
    out, runs = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
    lerobot_train.update_policy = recording_update_policy
    results, params = {}, {}
    for name, flags in runs.items():
        steps.clear()
        sys.argv = ["lerobot-train", *flags]
        lerobot_train.main()
        results[name] = list(steps)
        model, before = trained.pop("model", None), trained.pop("before", {})
        after = dict(model.named_parameters()) if model is not None else {}
        changed = [n for n, value in before.items() if not torch.equal(after[n].detach(), value)]
        params[name] = {"trainable": sorted(before), "changed": sorted(changed)}
        out.write_text(json.dumps(results))
        out.with_suffix(".params.json").write_text(json.dumps(params))
