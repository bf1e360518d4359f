"""Training curves from LeRobot's structured metrics: the local Trackio store lerobot-train writes.

The main job trains with `TRACKIO_FLAGS` and `TRACKIO_DIR=<run>/trackio` (`trackio_env`): LeRobot 0.7's
`TrackioLogger` then logs every `log_freq`-th step's metrics (its `MetricsTracker` averages, the policy's
output dict included) under `train/<name>` at the exact step into Trackio's local SQLite database
`<run>/trackio/lerobot-vla-main.db`, nothing sent anywhere. A `--resume=true` reattaches to the same Trackio run
(LeRobot saves the run name in the checkpoint's train_config.json) and logs again from the resumed step.

`read_training_metrics` reads that database read-only with sqlite3: Trackio's own reader locates stores through a
directory fixed when trackio is imported, while the job reads one store per run. What it relies on of Trackio's
schema (a `metrics` table with `id`, `step` and `metrics` JSON columns) is pinned by tests/test_main_job.py,
which writes the store with the real lerobot-train. Curves never depend on how lerobot-train formats its
console lines.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

PROJECT = "lerobot-vla-main"
# lerobot-train flags that make LeRobot log its training metrics to a local Trackio store (no account, no
# network, no model artifacts, no copy of the console)
TRACKIO_FLAGS = (
    "--trackio.enable=true",
    "--trackio.push_to_hub=false",
    "--trackio.disable_artifact=true",
    "--trackio.capture_console=false",
    f"--trackio.project={PROJECT}",
)
_BOOKKEEPING = {"steps", "samples", "episodes", "epochs"}


def store_dir(run_dir: str | Path) -> Path:
    """Where one run's Trackio store lives: beside lerobot-train's output_dir (which must not exist at start)."""
    return Path(run_dir) / "trackio"


def trackio_env(run_dir: str | Path) -> dict[str, str]:
    """The environment that points lerobot-train's Trackio logger at `run_dir`'s store."""
    return {"TRACKIO_DIR": str(store_dir(run_dir))}


def read_rows(store: str | Path) -> list[tuple[int, dict]]:
    """(step, metrics) of every row of the store's metrics table in write order; [] when there is none. A store
    cut short (a copy or a disk that ended mid-file) gives the rows read before the damage, never an error."""
    path = Path(store) / f"{PROJECT}.db"
    if not path.is_file():
        return []
    rows: list[tuple[int, dict]] = []
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as connection:
            for step, metrics in connection.execute("SELECT step, metrics FROM metrics ORDER BY id"):
                rows.append((int(step), json.loads(metrics)))
    except (sqlite3.DatabaseError, json.JSONDecodeError):  # malformed / truncated file: keep what was read
        pass
    return rows


def read_training_metrics(store: str | Path) -> list[dict[str, float]]:
    """Every logged training step of a run trained with `TRACKIO_FLAGS` (`store`: its `store_dir`): [{"step",
    "loss", "grad_norm", "lr", ..., <policy metrics such as "gateflow/gate_mean">}], sorted by step. A resumed
    launch's rows replace those of the interrupted one from its first step on (a step lower than the last one
    read starts a launch). [] when the run logged nothing."""
    records: list[dict[str, float]] = []
    for step, metrics in read_rows(store):
        train = {key.removeprefix("train/"): value for key, value in metrics.items() if key.startswith("train/")}
        if "loss" not in train:  # an eval row, or not LeRobot's training row
            continue
        if records and step <= records[-1]["step"]:  # a resumed launch: it replaces the rows from its step on
            records = [r for r in records if r["step"] < step]
        values = {k: float(v) for k, v in train.items() if k not in _BOOKKEEPING and isinstance(v, int | float)}
        records.append({"step": float(step), **values})
    return records
