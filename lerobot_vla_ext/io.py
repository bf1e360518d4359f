"""Atomic file writes: every file we write appears complete or not at all, so a crash never leaves half a file.

`atomic_path` is the one mechanism: a uniquely named temporary file in the destination's folder (two writers
never share it), written by the caller, flushed to disk (fsync) and renamed over the destination; on error the
temporary file is removed. The folder is fsynced after the rename so the new name survives a power loss.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; when the block succeeds it replaces `path` (parents created).

    Usage:
        with atomic_path("out/features.safetensors") as tmp:
            save_file(tensors, str(tmp))
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as written:
            os.fsync(written.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` atomically (`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """`data` as indented JSON (non-JSON values through `str`), written atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2, default=str) + "\n")


FULL_HASH_BYTES = 64 * 2**20  # files up to 64 MiB are hashed whole; larger ones by size, both ends and mtime


def fingerprint(path: str | Path) -> str:
    """A content key of a file or folder (every file below it): remaking a dataset or retraining a checkpoint
    in place changes it, so caches keyed by it never serve stale results. Files up to `FULL_HASH_BYTES` are
    hashed whole; a larger file by its size, its first and last MiB and its modification time."""
    import hashlib

    path = Path(path)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        size = file.stat().st_size
        digest.update(f"{file.relative_to(path) if file != path else file.name}\0{size}\0".encode())
        with open(file, "rb") as handle:
            if size <= FULL_HASH_BYTES:
                for block in iter(lambda: handle.read(2**20), b""):
                    digest.update(block)
            else:
                digest.update(handle.read(2**20))
                handle.seek(-(2**20), os.SEEK_END)
                digest.update(handle.read())
                digest.update(str(file.stat().st_mtime_ns).encode())
    return digest.hexdigest()[:32]
