"""Atomic writes: a file or a whole output folder appears complete or not at all.

A temporary sibling is written, flushed to disk (fsync) and renamed over the target; rename is atomic
on POSIX within one file system, which is why the temporary always lives in the target's own folder.
click's ``open_file(atomic=True)`` is not used: it replaces the target even when the block raised.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from ici_cli.errors import InputError, OutputExists, stop_if_asked

log = logging.getLogger(__name__)


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (the rename itself) to disk; a no-op where the OS does not allow it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_writable_folder(folder: Path) -> None:
    if not folder.exists():
        raise InputError("output folder does not exist", path=folder)
    if not folder.is_dir():
        raise InputError("is not a folder", path=folder)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError("output folder is not writable", path=folder)


def atomic_write(path: Path | str, write: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Call ``write(tmp_path)`` and rename the result onto ``path``.

    ``write`` receives a temporary path in the same folder (with the same suffix, so that libraries that
    choose a format by suffix still work). On any exception the temporary file is removed and ``path``
    is left untouched.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExists("exists; pass --overwrite to replace it", path=path)
    folder = path.parent if str(path.parent) else Path(".")
    _check_writable_folder(folder)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=folder)
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; a normal write would not
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        stop_if_asked()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(folder)
    return path


def atomic_write_bytes(path: Path | str, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), overwrite=overwrite)


def atomic_write_text(path: Path | str, text: str, *, overwrite: bool = False) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def _fsync_tree(root: Path) -> None:
    for folder, _dirs, files in os.walk(root):
        for name in files:
            with open(os.path.join(folder, name), "rb") as handle:
                os.fsync(handle.fileno())
        fsync_dir(Path(folder))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class OutputFolder:
    """Stage all outputs of one command in a hidden sibling folder, then move it into place at once.

    Use as a context manager::

        with OutputFolder(outdir, overwrite=False) as out:
            write_tiff(out.path("disparity.tif"), disparity)
        # outdir now exists with every file, or (after an exception) not at all

    With ``overwrite=True`` an existing folder is replaced only after the new one is complete; the old
    one is removed afterwards. A crash at any point leaves either the old or the new folder under the
    target name plus, at worst, a hidden ``.NAME.tmp-*`` folder that the next run ignores.
    """

    def __init__(self, target: Path | str, *, overwrite: bool = False) -> None:
        self.target = Path(target)
        self.overwrite = overwrite
        self.staging: Path | None = None

    def __enter__(self) -> OutputFolder:
        if self.target.exists() and not self.overwrite:
            raise OutputExists("exists; pass --overwrite to replace it", path=self.target)
        if self.target.exists() and not self.target.is_dir():
            raise InputError("exists and is not a folder", path=self.target)
        parent = self.target.parent if str(self.target.parent) else Path(".")
        if not parent.exists():
            try:
                parent.mkdir(parents=True)
            except OSError as exc:
                raise InputError(f"cannot create the output's parent folder ({exc.strerror})", path=parent) from exc
        _check_writable_folder(parent)
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.tmp-", dir=parent))
        os.chmod(self.staging, 0o777 & ~_umask())  # mkdtemp makes it private; the result should not be
        return self

    def path(self, relative: str | Path) -> Path:
        """Where to write ``relative`` inside the staged folder (its subfolders are created)."""
        if self.staging is None:
            raise RuntimeError("OutputFolder used outside its with-block")
        out = self.staging / relative
        out.parent.mkdir(parents=True, exist_ok=True)
        return out

    def files(self) -> list[str]:
        """Relative paths of every file written so far, sorted."""
        assert self.staging is not None
        return sorted(p.relative_to(self.staging).as_posix() for p in self.staging.rglob("*") if p.is_file())

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self.staging is not None
        if exc_type is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            return
        try:
            _fsync_tree(self.staging)
            stop_if_asked()  # a stop whose exception a library swallowed: nothing is committed
            old: Path | None = None
            if self.target.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.old-", dir=self.staging.parent))
                os.replace(self.target, old / "previous")
            os.replace(self.staging, self.target)
            fsync_dir(self.target.parent if str(self.target.parent) else Path("."))
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(self.staging, ignore_errors=True)
            raise
