"""Atomic writes: every file or folder we write appears complete or not at all, and two writers never mix.

`atomic_path` writes a file: a uniquely named temporary file in the destination's folder (two writers never
share it), written by the caller, flushed to disk (fsync) and renamed over the destination; on error the
temporary file is removed. The folder is fsynced after the rename so the new name survives a power loss.

`staged_folder` writes a folder the same way (a hidden staging folder beside it, renamed into place), under
`exclusive`: an flock on `.<name>.lock` beside the destination, which names its writers' pids, so a second
writer of the same destination fails at once, naming the first, and a killed writer holds nothing.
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


class Lock:
    """A held `exclusive` lock: its file descriptor and the pids recorded in it (its writers)."""

    def __init__(self, path: Path, fd: int):
        self.path, self.fd, self.pids = path, fd, [os.getpid()]
        self._write()

    def add_writer(self, pid: int) -> None:
        """Record a child process given `fd` (`subprocess.Popen(pass_fds=(lock.fd,))`): the kernel keeps the lock
        while any holder of the descriptor lives, so a writer that outlives its launcher still holds it."""
        self.pids.append(pid)
        self._write()

    def _write(self) -> None:
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, " ".join(map(str, self.pids)).encode(), 0)


@contextmanager
def exclusive(target: str | Path, owner: str, flag: str) -> Iterator[Lock]:
    """Hold `<parent>/.<name>.lock` while `owner` (a program's name) writes `target`; another holder fails at once
    with a FileExistsError naming the live writers' pids and `flag` (the option that chose `target`).

    The lock is an `fcntl.flock` on that file, which the kernel releases when the last process holding it dies:
    a killed writer leaves nothing held, and two processes can never both take it. The file names the writers'
    pids (`Lock.add_writer`), for the message only."""
    import fcntl

    target = Path(target).expanduser().absolute()
    check_writable(target, flag)
    target.parent.mkdir(parents=True, exist_ok=True)
    path = target.parent / f".{target.name}.lock"
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            recorded = os.pread(fd, 4096, 0).decode(errors="replace").split()
            os.close(fd)
            live = [pid for pid in recorded if pid.isdigit() and _alive(int(pid))] or recorded
            raise FileExistsError(
                f"Another {owner} (pid {', '.join(live) or 'unknown'}) is writing {target}; wait for it or choose "
                f"another {flag}."
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(fd)  # its last holder removed the file between our open and our lock: take the new one
    lock = Lock(path, fd)
    try:
        yield lock
    finally:
        path.unlink(missing_ok=True)  # while held: a process that opened this file takes the next one
        os.close(fd)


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
