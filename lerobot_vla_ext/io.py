"""Atomic writes: every file or folder we write appears complete or not at all, and two writers never mix.

`atomic_path` writes a file: a uniquely named temporary file in the destination's folder (two writers never
share it), written by the caller, flushed to disk (fsync) and renamed over the destination; on error the
temporary file is removed. The folder is fsynced after the rename so the new name survives a power loss.

`staged_folder` writes a folder the same way (a hidden staging folder beside it, renamed into place), under
`exclusive`: a lock file `.<name>.lock` beside the destination holding its owner's pid, so a second writer
of the same destination fails at once, naming the first, and a killed writer's lock is taken over.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def check_writable(path: str | Path, flag: str) -> None:
    """Refuse, before any work, a `path` (to be written, with its missing parents) below a folder this user
    cannot write: a PermissionError naming `flag`, the path and the folder."""
    path = Path(path).expanduser().absolute()
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"{flag} {path}: cannot write there ({folder} is not writable by this user); choose "
                              "a folder you can write to.")  # fmt: skip


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; when the block succeeds it replaces `path` (parents created).

    Usage:
        with atomic_path("out/features.safetensors") as tmp:
            save_file(tensors, str(tmp))
    """
    path = Path(path)
    check_writable(path, "writing")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_file(path.parent, f".{path.name}.", ".tmp")
    try:
        yield tmp
        with open(tmp, "rb") as written:
            os.fsync(written.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _new_file(folder: Path, prefix: str, suffix: str) -> Path:
    """A new, empty, uniquely named file in `folder` with the mode the umask gives (0644 under 022), as any other
    file this user writes: `tempfile.mkstemp` makes it 0600, and the renamed file would keep that, unreadable to
    another user training on a shared dataset."""
    import secrets

    while True:
        name = folder / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # the umask applies
            return name
        except FileExistsError:
            continue


@contextmanager
def exclusive(target: str | Path, owner: str, flag: str) -> Iterator[None]:
    """Hold `<parent>/.<name>.lock` while `owner` (a program's name) writes `target`; another holder fails at once
    with a FileExistsError naming its pid and `flag` (the option that chose `target`). The lock appears with its
    owner's pid already in it (a hard link of a written file); a lock whose process is gone is taken over."""
    target = Path(target).expanduser().absolute()
    check_writable(target, flag)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = target.parent / f".{target.name}.lock"
    mine = target.parent / f".{target.name}.lock.{os.getpid()}"
    mine.write_text(str(os.getpid()))
    try:
        for _ in range(2):
            try:
                os.link(mine, lock)
                break
            except FileExistsError:
                try:
                    holder = int(lock.read_text())
                except (OSError, ValueError):
                    holder = 0
                if holder and _alive(holder):
                    raise FileExistsError(
                        f"Another {owner} (pid {holder}) is writing {target}; wait for it or choose another {flag}."
                    ) from None
                lock.unlink(missing_ok=True)  # stale: its writer was killed
        else:
            raise FileExistsError(f"Could not take {lock}; remove it if no {owner} is running.")
    finally:
        mine.unlink(missing_ok=True)
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


@contextmanager
def staged_folder(
    target: str | Path,
    owner: str,
    flag: str,
    overwrite: bool | None = False,
    replaceable: Callable[[Path], None] | None = None,
) -> Iterator[Path]:
    """Yield a not-yet-existing folder to write in; it is renamed to `target` when the block succeeds.

    Under `exclusive(target, owner, flag)`. Before any work, raises FileExistsError when `target` exists and
    `overwrite` is False (`--overwrite` is offered) or None (the program never replaces a folder), or when
    `replaceable(target)` raises. Staging folders of killed writers (`.<name>.*.partial`) are removed. On an
    exception the staging folder is deleted and `target` is left as it was; a replaced folder is deleted only
    once the new one is in place.
    """
    target = Path(target).expanduser().absolute()
    if target.exists() and not overwrite:
        fix = "pass --overwrite to replace it, or" if overwrite is False else f"{owner} never replaces a folder:"
        raise FileExistsError(f"{flag} {target} already exists; {fix} choose another {flag}.")
    with exclusive(target, owner, flag):
        if target.exists() or target.is_symlink():
            if replaceable is not None:
                replaceable(target)
        for stale in target.parent.glob(f".{target.name}.*.partial"):  # no other writer holds the lock
            shutil.rmtree(stale, ignore_errors=True)
        staging_parent = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
        try:
            staged = staging_parent / target.name
            yield staged
            if not staged.is_dir():
                raise RuntimeError(f"{owner} wrote nothing to {staged}.")
            if target.exists() or target.is_symlink():
                if not overwrite:
                    raise FileExistsError(f"{flag} {target} appeared while {owner} was writing it; nothing replaced.")
                if replaceable is not None:
                    replaceable(target)  # nothing else took its place meanwhile
                # Folders cannot be atomically replaced: move the old one aside first, delete it after.
                os.replace(target, staging_parent / "replaced")
            try:
                os.replace(staged, target)
            except BaseException:
                if (staging_parent / "replaced").exists():  # put the old folder back: it is never lost
                    os.replace(staging_parent / "replaced", target)
                raise
            _fsync_folder(target.parent)
        finally:
            shutil.rmtree(staging_parent, ignore_errors=True)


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


def sha256_file(path: str | Path) -> str:
    """The sha256 of a file's content, read in 1 MiB blocks (about 1 s per GB)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(2**20), b""):
            digest.update(block)
    return digest.hexdigest()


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
