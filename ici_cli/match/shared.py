"""Arrays that a match shares with its strip worker processes instead of sending them through pipes.

A 20 000-trigger stack of 9 views is 76 MB and its five maps 126 MB. Sent through the process pool's pipes,
every byte is pickled, written, read and unpickled, and the parent then copies each strip's maps into the
whole maps: about 1 s of the parent's CPU (4.0 s in all, 2.7–3.1 s now) on a 2-core machine whose cores the
two workers need. Here the parent
puts the images in one block of shared memory and allocates the maps in another; each worker reads its strip
and writes its maps where they belong, and only the task's few numbers travel.

A block is a file in /dev/shm (memory, not disk) mapped by the parent and by each worker. The parent removes
the files once the match is over (or has failed); its arrays keep their memory while they are referenced.
A parent killed outright leaves its files behind, and the next match removes those of processes that are gone.
"""

from __future__ import annotations

import mmap
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: where the blocks live: a RAM-backed filesystem on Linux; elsewhere the pipes are used
SHARED_FOLDER = Path("/dev/shm")
PREFIX = "ici-strips-"
ALIGN = 64  # bytes: every array starts on a cache line


@dataclass(frozen=True)
class SharedBlock:
    """Where a block's arrays lie: its file, its size in bytes, and each array's name, shape, dtype and byte
    offset."""

    path: str
    size: int
    arrays: tuple[tuple[str, tuple[int, ...], str, int], ...]


def available() -> bool:
    """Whether shared blocks can be made here (Linux with /dev/shm writable)."""
    return SHARED_FOLDER.is_dir() and os.access(SHARED_FOLDER, os.W_OK)


def _views(buffer, block: SharedBlock) -> dict[str, np.ndarray]:
    return {name: np.ndarray(shape, np.dtype(dtype), buffer=buffer, offset=offset)
            for name, shape, dtype, offset in block.arrays}


def _map(path: str, size: int, *, create: bool) -> mmap.mmap:
    flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
    fd = os.open(path, flags, 0o600)
    try:
        if create:
            try:
                # reserve the memory now: a full /dev/shm (64 MiB in a default Docker container) then fails
                # here with ENOSPC, where a sparse file would kill the process with SIGBUS at first touch
                os.posix_fallocate(fd, 0, max(size, 1))
            except OSError:
                os.unlink(path)
                raise
        return mmap.mmap(fd, max(size, 1))
    finally:
        os.close(fd)  # the mapping stays


def create_block(specs: dict[str, tuple[tuple[int, ...], np.dtype]], tag: str) -> tuple[SharedBlock, dict]:
    """A new block holding an array per ``specs`` entry (name -> (shape, dtype)), zeroed; its views.

    Raises OSError when /dev/shm cannot hold it."""
    remove_orphans()
    arrays, offset = [], 0
    for name, (shape, dtype) in specs.items():
        dtype = np.dtype(dtype)
        arrays.append((name, tuple(int(n) for n in shape), dtype.str, offset))
        offset += -(-int(np.prod(shape, dtype=np.int64)) * dtype.itemsize // ALIGN) * ALIGN
    path = str(SHARED_FOLDER / f"{PREFIX}{os.getpid()}-{tag}-{os.urandom(4).hex()}")
    block = SharedBlock(path, offset, tuple(arrays))
    return block, _views(_map(path, block.size, create=True), block)


def remove_block(block: SharedBlock | None) -> None:
    """Remove a block's file; arrays still referenced keep their memory until they are freed."""
    if block is not None:
        try:
            os.unlink(block.path)
        except FileNotFoundError:
            pass


def remove_orphans() -> None:
    """Remove the blocks of processes that no longer run (a parent killed outright cannot remove its own)."""
    try:
        entries = list(SHARED_FOLDER.glob(PREFIX + "*"))
    except OSError:
        return
    for entry in entries:
        try:
            pid = int(entry.name[len(PREFIX):].split("-", 1)[0])
        except ValueError:
            continue
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            try:
                entry.unlink()
            except OSError:
                pass
        except PermissionError:  # another user's process, alive
            pass


def attach_block(block: SharedBlock) -> dict[str, np.ndarray]:
    """The views of a block made by the parent (in a worker process).

    Mapped afresh for every strip and let go with its views: a pool kept for a batch's next captures then holds
    no block of a match that is over (mapping costs only the page faults of the strip's own pages)."""
    return _views(_map(block.path, block.size, create=False), block)
