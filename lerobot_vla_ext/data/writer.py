"""Writing LeRobotDataset v3 folders so that an interrupted or failed run leaves nothing that loads.

A dataset is built in a hidden staging folder beside its destination and renamed into place only once
it is finalized; an existing dataset is replaced only when asked (`overwrite=True`). Each maker also
records how it was made (its options, per-episode seeds, success) in `meta/vla_ext_maker.json`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lerobot_vla_ext.io import staged_folder
from lerobot_vla_ext.maker_record import MAKER_RECORD, write_maker_record


def check_replaceable(root: Path) -> None:
    """Raise unless `root` may be replaced by a maker: only a dataset folder one of our makers wrote (its
    meta/info.json and maker record), never the working folder or one of its parents, a file or anything else."""
    here = Path.cwd().resolve()
    if root == here or root in here.parents or root == Path.home().resolve():
        raise FileExistsError(f"Refusing to replace {root}: it is the working folder, a parent of it or home.")
    if not root.is_dir():
        raise FileExistsError(f"Refusing to replace {root}: it is not a folder. Move it away or choose another --root.")
    if not (root / "meta" / "info.json").is_file() or not (root / MAKER_RECORD).is_file():
        entries = sorted(p.name for p in root.iterdir())[:5]
        raise FileExistsError(
            f"Refusing to replace {root}: it is not a dataset made by lerobot-vla-data (no meta/info.json and "
            f"{MAKER_RECORD}; it holds {entries}). Move it away or choose another --root."
        )


@contextmanager
def staged_dataset_root(root: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a not-yet-existing folder to build the dataset in; move it to `root` on success.

    Raises FileExistsError before any work when `root` exists and `overwrite` is False, or when what is at
    `root` is not a dataset of ours (`check_replaceable`), or when another maker is writing `root`
    (`lerobot_vla_ext.io.staged_folder`). On an exception the staging folder is deleted and `root` is left as
    it was.
    """
    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"Dataset folder {root} already exists. Pass overwrite=True (--overwrite) to replace it.")
    with staged_folder(root, "maker", "--root", overwrite=overwrite, replaceable=check_replaceable) as staged:
        yield staged


@contextmanager
def _without_datasets_bars() -> Iterator[None]:
    """No `Map:` progress bars of the `datasets` library (LeRobot's writer runs them) between the maker's own."""
    from datasets.utils import logging as datasets_logging

    shown = datasets_logging.is_progress_bar_enabled()
    datasets_logging.disable_progress_bar()
    try:
        yield
    finally:
        if shown:
            datasets_logging.enable_progress_bar()


@contextmanager
def staged_dataset(root: str | Path, overwrite: bool, record: dict[str, Any], **create_kwargs: Any) -> Iterator[Any]:
    """Yield a new image-file `LeRobotDataset` (write mode) that appears at `root` only if the body finishes.

    `create_kwargs` go to `LeRobotDataset.create` (repo_id, fps, features, robot_type). On success the
    dataset is finalized and `record` (filled in by the body) is written as its maker record.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with _without_datasets_bars(), staged_dataset_root(root, overwrite) as staged:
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
    expert: str = "The expert",
    advice: str = "Raise --max-attempts-per-episode, or pass --keep-failures.",
) -> int:
    """The expert loop of one task: attempt until `wanted` episodes are kept; returns the number of attempts.

    `attempt(n)` rolls out attempt n (0, 1, ...) into the dataset's episode buffer and returns its record entry
    and whether it succeeded; successes (and failures when `keep_failures`) are saved by `finish_attempt`.
    Raises RuntimeError, naming `expert` and giving `advice`, once `max_attempts` attempts kept fewer than
    `wanted`.
    """
    kept, attempts = 0, 0
    while kept < wanted:
        if attempts >= max_attempts:
            raise RuntimeError(
                f"{expert} succeeded in {kept} of {attempts} attempts; {wanted} episodes were asked. {advice}"
            )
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


def image_feature(height: int, width: int) -> dict[str, Any]:
    """LeRobot feature spec of an RGB image stored as image files (no video decoder needed)."""
    return {"dtype": "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]}


def vector_feature(names: list[str]) -> dict[str, Any]:
    return {"dtype": "float32", "shape": (len(names),), "names": list(names)}
