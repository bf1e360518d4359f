"""Training curves from LeRobot's structured metrics: the wandb offline runs lerobot-train writes.

The main job trains with `--wandb.enable=true --wandb.mode=offline` (`WANDB_FLAGS`): LeRobot's `WandBLogger`
then logs every `log_freq`-th step's metrics (its `MetricsTracker` averages, the policy's output dict
included) as a wandb history record with the exact step, into
`<output_dir>/wandb/offline-run-<time>-<id>/run-<id>.wandb`, nothing sent anywhere. A `--resume=true`
continues the same wandb run id in a new offline-run folder. `read_training_metrics` reads those files with
wandb's own record reader, so the curves never depend on how lerobot-train formats its console lines.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

# lerobot-train flags that make LeRobot log its training metrics as a wandb offline run in its output_dir
# (no account, no network, no model artifacts).
WANDB_FLAGS = (
    "--wandb.enable=true",
    "--wandb.mode=offline",
    "--wandb.disable_artifact=true",
    "--wandb.project=lerobot-vla-main",
)
_BOOKKEEPING = {"_step", "_runtime", "_timestamp", "steps", "samples", "episodes", "epochs"}


def launch_history(path: Path) -> list[dict[str, float]]:
    """The "train/" history records of one .wandb file, in order: {"step": ..., <metric>: ...}. Reading stops
    at a record that was cut short (a process killed while writing): what came before it is kept. wandb's
    reader signals a short or corrupt file with AssertionError, which is why that is caught."""
    from wandb.proto import wandb_internal_pb2
    from wandb.sdk.internal.datastore import DataStore

    store = DataStore()
    try:
        store.open_for_scan(str(path))
    except (AssertionError, struct.error):  # killed before wandb wrote the file's header
        return []
    records = []
    while True:
        try:
            data = store.scan_data()
        except (AssertionError, struct.error):  # the datastore's checks of a truncated last record
            break
        if data is None:
            break
        record = wandb_internal_pb2.Record()
        record.ParseFromString(data)
        if record.WhichOneof("record_type") != "history":
            continue
        items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
        train = {key.removeprefix("train/"): value for key, value in items.items() if key.startswith("train/")}
        if "steps" not in train or "loss" not in train:  # an eval record, or not LeRobot's training record
            continue
        values = {k: float(v) for k, v in train.items() if k not in _BOOKKEEPING and isinstance(v, int | float)}
        records.append({"step": float(train["steps"]), **values})
    return records


def wandb_run_files(output_dir: str | Path) -> list[Path]:
    """The .wandb files of a lerobot-train output_dir, oldest launch first (folder names start with the
    launch time)."""
    return sorted(Path(output_dir).glob("wandb/offline-run-*/run-*.wandb"), key=lambda p: p.parent.name)


def read_training_metrics(output_dir: str | Path) -> list[dict[str, float]]:
    """Every logged training step of a lerobot-train output_dir trained with `WANDB_FLAGS`: [{"step", "loss",
    "grad_norm", "lr", ..., <policy metrics such as "gateflow/gate_mean">}], sorted by step. A resumed launch's
    records replace those of the interrupted one from its first step on. [] when the run logged nothing."""
    records: list[dict[str, float]] = []
    for path in wandb_run_files(output_dir):
        launch = launch_history(path)
        if launch:
            records = [r for r in records if r["step"] < launch[0]["step"]] + launch
    return records
