"""Watching a folder for captures as they arrive (``ici run --watch INCOMING``).

A capture folder is taken once it is complete: it holds a capture (``capture.tif`` + ``capture.json``, or a
left/right pair) and none of its files changed in size or time for ``settle_s`` seconds. A folder renamed into
place is complete at once and taken after the settle time; one still being copied keeps changing and waits. A
folder whose files change again after it was taken is taken again (its new contents have a new job hash).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ici_cli.errors import InputError, stop_if_asked
from ici_cli.run import Capture, find_capture

#: seconds between two looks at the folder
POLL_S = 0.5
#: name endings of folders still being written by common copy tools (rsync, browsers, our own staging)
PARTIAL = (".tmp", ".part", ".partial", ".crdownload", ".filepart")


@dataclass(frozen=True)
class Arrival:
    """A complete capture and when its folder was first seen (``time.monotonic()`` seconds)."""

    capture: Capture
    first_seen: float


def _signature(folder: Path) -> tuple:
    """What changes while a folder is written: every file's name, size and modification time."""
    entries = []
    for path in sorted(folder.rglob("*")):
        try:
            if path.is_file():
                stat = path.stat()
                entries.append((str(path.relative_to(folder)), stat.st_size, stat.st_mtime_ns))
        except FileNotFoundError:  # removed while we looked: the folder is still changing
            entries.append((str(path), -1, -1))
    return tuple(entries)


def arrivals(incoming: Path, *, settle_s: float, idle_exit_s: float | None, clock: Callable[[], float] = time.monotonic,
             sleep: Callable[[float], None] = time.sleep) -> Iterator[Arrival]:
    """Yield each complete capture in ``incoming`` once (again when its files change), until no capture arrived for
    ``idle_exit_s`` seconds after the last one was processed (None: forever). Folders present at the start count
    as arrivals."""
    incoming = Path(incoming)
    if not incoming.is_dir():
        raise InputError("is not a folder to watch", path=incoming)
    first_seen: dict[str, float] = {}
    pending: dict[str, tuple[tuple, float]] = {}  # name -> (signature, since when unchanged)
    taken: dict[str, tuple] = {}
    last_work = clock()
    while True:
        stop_if_asked()
        now = clock()
        for folder in sorted(p for p in incoming.iterdir() if p.is_dir()):
            name = folder.name
            if name.startswith(".") or name.endswith(PARTIAL):
                continue
            first_seen.setdefault(name, now)
            signature = _signature(folder)
            if taken.get(name) == signature:
                continue
            previous = pending.get(name)
            if previous is None or previous[0] != signature:
                pending[name] = (signature, now)
                continue
            if now - previous[1] < settle_s:
                continue
            try:
                capture = find_capture(folder)
            except InputError:  # complete-looking but no capture (yet): keep watching it
                continue
            taken[name] = signature
            del pending[name]
            yield Arrival(capture, first_seen.pop(name))
            last_work = clock()  # resumed after the caller processed it: processing is not idle time
        if idle_exit_s is not None and clock() - last_work >= idle_exit_s:
            return
        sleep(POLL_S)
