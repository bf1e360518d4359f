"""The record our dataset makers write beside LeRobot's metadata, `<root>/meta/vla_ext_maker.json`: how the dataset
was made (the maker's options, every episode and failed attempt, per-task expert statistics). The makers write it
(lerobot_vla_ext.data.writer); the envs' render check and the tools read it."""

import json
from pathlib import Path
from typing import Any

from lerobot_vla_ext.io import write_json_atomic

MAKER_RECORD = Path("meta") / "vla_ext_maker.json"


def write_maker_record(dataset_root: Path, record: dict[str, Any]) -> Path:
    """Write `record` as JSON to `<dataset_root>/meta/vla_ext_maker.json` (atomically)."""
    return write_json_atomic(Path(dataset_root) / MAKER_RECORD, record)


def read_maker_record(dataset_root: str | Path) -> dict[str, Any]:
    return json.loads((Path(dataset_root) / MAKER_RECORD).read_text())
