"""The workspace lock: one ``ici run`` at a time writes into a workspace.

An exclusive ``flock`` on ``WORKSPACE/.ici-run.lock``; the kernel drops it when the process ends, however
it ends (SIGKILL included), so a crashed run never leaves a stale lock. The file says who holds it.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from pathlib import Path

from ici_cli.errors import InputError

LOCK_NAME = ".ici-run.lock"


class WorkspaceBusy(InputError):
    """Another run holds the workspace (exit code 2, like any input that cannot be used now)."""


class WorkspaceLock:
    """``with WorkspaceLock(folder, wait_s=0):`` hold the workspace or raise WorkspaceBusy (after waiting)."""

    def __init__(self, folder: Path, *, wait_s: float = 0.0) -> None:
        self.folder = Path(folder)
        self.wait_s = wait_s
        self.handle = None

    def __enter__(self) -> WorkspaceLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK_NAME
        handle = open(path, "a+", encoding="utf-8")
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    handle.seek(0)
                    holder = handle.read().strip() or "another process"
                    handle.close()
                    hint = "" if self.wait_s else "; --wait SECONDS to wait for it"
                    raise WorkspaceBusy(f"is in use by another `ici run` ({holder}){hint}", path=self.folder) from None
                time.sleep(0.2)
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}))
        handle.flush()
        self.handle = handle
        return self

    def __exit__(self, *exc) -> None:
        if self.handle is not None:
            self.handle.seek(0)
            self.handle.truncate()
            fcntl.flock(self.handle, fcntl.LOCK_UN)
            self.handle.close()
            self.handle = None
