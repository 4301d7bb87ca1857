"""Atomic writes: a failure mid-write leaves neither a partial file nor a partial folder."""

from __future__ import annotations

import os

import pytest

from ici_cli.errors import InputError, OutputExists
from ici_cli.io.atomic import OutputFolder, atomic_write, atomic_write_bytes


def _siblings(folder):
    return sorted(p.name for p in folder.iterdir())


def test_failure_mid_write_leaves_no_file(tmp_path):
    def write_half_then_fail(tmp):
        tmp.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        atomic_write(tmp_path / "out.bin", write_half_then_fail)
    assert _siblings(tmp_path) == []


def test_failure_keeps_the_previous_file(tmp_path):
    atomic_write_bytes(tmp_path / "out.bin", b"old")
    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "out.bin", lambda tmp: (_ for _ in ()).throw(RuntimeError("boom")), overwrite=True)
    assert (tmp_path / "out.bin").read_bytes() == b"old"
    assert _siblings(tmp_path) == ["out.bin"]


def test_existing_file_is_refused_without_overwrite(tmp_path):
    atomic_write_bytes(tmp_path / "out.bin", b"old")
    with pytest.raises(OutputExists, match="--overwrite"):
        atomic_write_bytes(tmp_path / "out.bin", b"new")
    atomic_write_bytes(tmp_path / "out.bin", b"new", overwrite=True)
    assert (tmp_path / "out.bin").read_bytes() == b"new"


def test_written_files_have_normal_permissions(tmp_path):
    atomic_write_bytes(tmp_path / "out.bin", b"x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "out.bin").stat().st_mode & 0o777 == 0o666 & ~mask


def test_output_folder_appears_whole_or_not_at_all(tmp_path):
    target = tmp_path / "result"
    with pytest.raises(ValueError):
        with OutputFolder(target) as out:
            out.path("a.txt").write_text("a")
            raise ValueError("failure after the first file")
    assert _siblings(tmp_path) == []
    with OutputFolder(target) as out:
        out.path("sub/b.txt").write_text("b")
        assert not target.exists()  # nothing visible until the block completes
    assert (target / "sub" / "b.txt").read_text() == "b"


def test_output_folder_overwrite_replaces_only_when_complete(tmp_path):
    target = tmp_path / "result"
    with OutputFolder(target) as out:
        out.path("old.txt").write_text("old")
    with pytest.raises(OutputExists):
        with OutputFolder(target):
            pass
    with pytest.raises(RuntimeError):
        with OutputFolder(target, overwrite=True) as out:
            out.path("new.txt").write_text("new")
            raise RuntimeError("crash")
    assert _siblings(target) == ["old.txt"]
    with OutputFolder(target, overwrite=True) as out:
        out.path("new.txt").write_text("new")
    assert _siblings(target) == ["new.txt"]
    assert _siblings(tmp_path) == ["result"]


def test_unwritable_output_folder(tmp_path, monkeypatch):
    # CI runs as root, which may write anywhere; the permission check is what is tested here
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if str(path) == str(tmp_path) else real_access(path, mode))
    with pytest.raises(InputError, match="not writable"):
        atomic_write_bytes(tmp_path / "x", b"x")
    with pytest.raises(InputError, match="not writable"):
        with OutputFolder(tmp_path / "out"):
            pass
    assert _siblings(tmp_path) == []


def test_output_parent_that_is_a_file(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        atomic_write_bytes(tmp_path / "file" / "x", b"x")


def test_a_stop_that_a_library_swallowed_still_commits_nothing(tmp_path, monkeypatch):
    """A SIGTERM whose exception a library's bare ``except:`` swallowed (an optional import, say) is still
    honoured where an output would be renamed into place: the staged folder and file are removed."""
    import signal

    from ici_cli import errors

    monkeypatch.setattr(errors, "STOP_SIGNALS", [])
    errors.STOP_SIGNALS.append(signal.SIGTERM)
    with pytest.raises(errors.Terminated):
        with OutputFolder(tmp_path / "out") as out:
            out.path("a.txt").write_text("x")
    with pytest.raises(errors.Terminated):
        atomic_write_bytes(tmp_path / "b.bin", b"x")
    assert list(tmp_path.iterdir()) == []
