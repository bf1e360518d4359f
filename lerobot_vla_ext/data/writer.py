"""Writing LeRobotDataset v3 folders so that an interrupted or failed run leaves nothing that loads.

A dataset is built in a hidden staging folder beside its destination and renamed into place only once
it is finalized; an existing dataset is replaced only when asked (`overwrite=True`). Each maker also
records how it was made (its options, per-episode seeds, success) in `meta/vla_ext_maker.json`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lerobot_vla_ext.io import write_json_atomic

MAKER_RECORD = Path("meta") / "vla_ext_maker.json"


@contextmanager
def staged_dataset_root(root: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a not-yet-existing folder to build the dataset in; move it to `root` on success.

    Raises FileExistsError before any work when `root` exists and `overwrite` is False. On an exception
    the staging folder is deleted and `root` is left as it was.
    """
    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"Dataset folder {root} already exists. Pass overwrite=True (--overwrite) to replace it.")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging_parent = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".partial", dir=root.parent))
    try:
        staged = staging_parent / root.name
        yield staged
        if not staged.is_dir():
            raise RuntimeError(f"The dataset maker wrote nothing to {staged}.")
        if root.exists():
            # Directories cannot be atomically replaced: move the old one aside first, delete it after.
            os.replace(root, staging_parent / "replaced")
        os.replace(staged, root)
    finally:
        shutil.rmtree(staging_parent, ignore_errors=True)


@contextmanager
def staged_dataset(root: str | Path, overwrite: bool, record: dict[str, Any], **create_kwargs: Any) -> Iterator[Any]:
    """Yield a new image-file `LeRobotDataset` (write mode) that appears at `root` only if the body finishes.

    `create_kwargs` go to `LeRobotDataset.create` (repo_id, fps, features, robot_type). On success the
    dataset is finalized and `record` (filled in by the body) is written as its maker record.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with staged_dataset_root(root, overwrite) as staged:
        dataset = LeRobotDataset.create(root=staged, use_videos=False, **create_kwargs)
        try:
            yield dataset
        except BaseException:
            # Flush the writer now: left to garbage collection it would write into the deleted staging folder.
            with contextlib.suppress(Exception):
                dataset.finalize()
            raise
        dataset.finalize()
        write_maker_record(staged, record)


def finish_attempt(dataset, record: dict[str, Any], entry: dict[str, Any], keep: bool) -> bool:
    """End one expert attempt: save its buffered frames as the next episode and list it in record["episodes"]
    (keep), or drop them and list it in record["failed_attempts"]. Returns `keep`."""
    if keep:
        dataset.save_episode()
        record["episodes"].append({"episode_index": len(record["episodes"]), **entry})
    else:
        dataset.clear_episode_buffer()
        record["failed_attempts"].append(entry)
    return keep


def collect_task_episodes(
    dataset,
    record: dict[str, Any],
    attempt: Callable[[int], tuple[dict[str, Any], bool]],
    wanted: int,
    max_attempts: int,
    keep_failures: bool,
    progress=None,
) -> int:
    """The expert loop of one task: attempt until `wanted` episodes are kept; returns the number of attempts.

    `attempt(n)` rolls out attempt n (0, 1, ...) into the dataset's episode buffer and returns its record entry
    and whether it succeeded; successes (and failures when `keep_failures`) are saved by `finish_attempt`.
    Raises RuntimeError once `max_attempts` attempts kept fewer than `wanted` (the caller names the task).
    """
    kept, attempts = 0, 0
    while kept < wanted:
        if attempts >= max_attempts:
            raise RuntimeError(f"succeeded in {kept} of {attempts} attempts; {wanted} episodes were asked")
        entry, success = attempt(attempts)
        attempts += 1
        if finish_attempt(dataset, record, entry, keep=success or keep_failures):
            kept += 1
            if progress is not None:
                progress.update(1)
    return attempts


def task_summary(record: dict[str, Any], key: str, task: Any, description: str, started: float) -> dict[str, Any]:
    """Expert statistics of one task (every attempt whose `entry[key] == task`) for the maker record."""
    outcomes = [e["success"] for e in record["episodes"] + record["failed_attempts"] if e[key] == task]
    return {
        "description": description,
        "attempts": len(outcomes),
        "successes": sum(outcomes),
        "success_rate": sum(outcomes) / max(len(outcomes), 1),
        "seconds": round(time.perf_counter() - started, 2),
    }


def write_maker_record(dataset_root: Path, record: dict[str, Any]) -> Path:
    """Write `record` as JSON to `<dataset_root>/meta/vla_ext_maker.json` (atomically)."""
    return write_json_atomic(Path(dataset_root) / MAKER_RECORD, record)


def read_maker_record(dataset_root: str | Path) -> dict[str, Any]:
    return json.loads((Path(dataset_root) / MAKER_RECORD).read_text())


def image_feature(height: int, width: int) -> dict[str, Any]:
    """LeRobot feature spec of an RGB image stored as image files (no video decoder needed)."""
    return {"dtype": "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]}


def vector_feature(names: list[str]) -> dict[str, Any]:
    return {"dtype": "float32", "shape": (len(names),), "names": list(names)}
