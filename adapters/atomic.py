"""Atomic file writes (a temporary file in the same folder, fsync, then rename, so a crash never leaves
half a file under the real name) and the kit's one durability code: `fsync_file`, `fsync_dir` and
`make_durable` (one barrier for a batch of files) are what every writer of the kit calls; nothing else calls
os.fsync.

The temporary file is created with mode 0666 and the kernel applies the process umask, so the result has the
permissions `open()` would give; the umask is never read or changed (changing it, even for a moment, races
with every other thread that creates files)."""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import secrets
from pathlib import Path
from typing import IO, Iterable, Iterator

TEMP_SUFFIX = ".tmp"


def _temp_name(path: Path) -> Path:
    # the writer's pid in the name lets a later run tell a crashed writer's leftovers from a live writer's file
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TEMP_SUFFIX}")


@contextlib.contextmanager
def atomic_path(path: str | Path, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is fsynced and renamed onto `path`.

    `durable=False` skips the fsyncs: the file is still never seen half-written under its name, but a power
    loss may lose it (for outputs written every frame, where a sync per file would eat the frame budget)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = _temp_name(path)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:  # a name collision: draw another
            continue
    try:
        yield tmp
        if durable:
            fsync_file(tmp)
        os.replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | Path, data: bytes, durable: bool = True) -> None:
    with atomic_path(path, durable) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Delete the temporary files a killed writer of `path` left behind (those of live processes stay)."""
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f".{path.name}.*{TEMP_SUFFIX}"):
        pid = tmp.name[len(path.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and pid_alive(int(pid)):
            continue
        with contextlib.suppress(OSError):
            tmp.unlink()
            removed.append(tmp)
    return removed


def pid_alive(pid: int) -> bool:
    """Whether a process of that id exists (a writer's leftovers are stale once it is gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def fsync_file(target: str | Path | IO) -> None:
    """Make a file's data durable: a path (opened read-only for the call) or an open file object (flushed
    first, e.g. an append-only log after each line)."""
    if hasattr(target, "fileno"):
        target.flush()
        os.fsync(target.fileno())
        return
    fd = os.open(target, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | Path) -> None:
    """Make a folder's entries (files created or renamed in it) durable."""
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        fsync_file(folder)


def _syncfs_call():
    """libc's syncfs (Linux): one call makes every file of a filesystem durable; None where there is none."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.syncfs
    except (OSError, AttributeError):
        return None


_SYNCFS = _syncfs_call()


def make_durable(files: Iterable[str | Path], root: str | Path) -> int:
    """One durability barrier for a batch of files written under `root`: syncfs of root's filesystem where
    Linux has it (one call, however many files: on SD/eMMC storage an fsync per file eats a frame budget),
    else an fsync per file and per folder that gained entries. Returns the number of sync calls made."""
    if _SYNCFS is not None:
        fd = os.open(root, os.O_RDONLY)
        try:
            if _SYNCFS(fd) == 0:
                return 1
        finally:
            os.close(fd)
    calls, folders = 0, set()
    for f in files:
        fsync_file(f)
        folders.add(Path(f).parent)
        calls += 1
    for d in folders:
        fsync_dir(d)
        calls += 1
    return calls
