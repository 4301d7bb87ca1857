"""The reliability suite, part 2: what the operating system does to a run (permissions, a full disk) and
readers fed random bytes and mutated valid files (hypothesis): always a clean one-line error, never a crash."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings, strategies as st

from ici_cli.cli.main import cli
from ici_cli.errors import IciError

REPO = Path(__file__).resolve().parents[2]
PAIR = REPO / "sample_data" / "stereo" / "ground_truth" / "rectified"


def _without_root_overrides():
    """A preexec function for a child to which permission bits apply. Root overrides them (CAP_DAC_OVERRIDE,
    CAP_DAC_READ_SEARCH), so for root the child drops both from its bounding set before it executes Python:
    it stays uid 0 but is refused what the bits refuse, as any user would be."""
    if os.geteuid() != 0:
        return None

    def drop():
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        for capability in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            if libc.prctl(24, capability, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")

    return drop


def _match_fails_in_one_line(folder: Path, output: Path, *needles: str) -> None:
    """`ici match` on the pair in ``folder`` into ``output``: exit 2, one line with the needles, no output."""
    env = {**os.environ, "HOME": "/tmp"}
    result = subprocess.run([sys.executable, "-m", "ici_cli", "match", str(folder / "left.png"),
                             str(folder / "right.png"), "-o", str(output)], capture_output=True, text=True,
                            preexec_fn=_without_root_overrides(), env=env, cwd="/tmp")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and all(needle in lines[0] for needle in needles), result.stderr
    assert not output.exists()


def _copy_pair(folder: Path) -> None:
    for side in ("left", "right"):
        shutil.copy(PAIR / f"{side}.png", folder / f"{side}.png")


def test_unreadable_file(tmp_path):
    _copy_pair(tmp_path)
    os.chmod(tmp_path / "right.png", 0o000)
    try:
        _match_fails_in_one_line(tmp_path, tmp_path / "out", "right.png", "not readable")
    finally:
        os.chmod(tmp_path / "right.png", 0o644)


def test_output_folder_not_writable(tmp_path):
    _copy_pair(tmp_path)
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o555)
    try:
        _match_fails_in_one_line(tmp_path, locked / "out", "locked", "not writable")
    finally:
        os.chmod(locked, 0o755)


def test_disk_full_during_a_write(tmp_path, monkeypatch):
    """ENOSPC in the middle of writing the third file: one line, exit 1, no output folder, no staging left."""
    import tifffile

    real = tifffile.imwrite
    calls = {"n": 0}

    def full(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(tifffile, "imwrite", full)
    result = CliRunner().invoke(cli, ["match", str(PAIR / "left.png"), str(PAIR / "right.png"), "--min-disparity",
                                      "16", "--max-disparity", "71", "-o", str(tmp_path / "out")])
    lines = result.output.strip().splitlines()
    assert result.exit_code != 0 and len(lines) == 1 and "No space left on device" in lines[0], result.output
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


# readers under fuzzing: each takes a path and must raise nothing but IciError (the one-line errors)
def _readers():
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.capture import read_capture
    from ici_cli.io.images import read_image, read_tiff
    from ici_cli.io.maps import read_map
    from ici_cli.io.spaces import read_model, read_spaces

    return {
        "image.png": read_image, "stack.tif": read_tiff, "map.pfm": read_map, "map.tif": read_map,
        "calibration.json": read_calibration, "spaces.json": read_spaces, "model.json": read_model,
        "capture.tif": read_capture,
    }


def _valid_bytes(name: str, tmp: Path) -> bytes:
    from ici_cli.io.images import write_image, write_tiff
    from ici_cli.io.maps import write_map, write_pfm

    path = tmp / name
    if name == "image.png":
        write_image(path, (np.arange(64 * 48) % 251).astype(np.uint8).reshape(48, 64), overwrite=True)
    elif name in ("stack.tif", "capture.tif"):
        write_tiff(path, (np.arange(3 * 20 * 16) % 251).astype(np.uint8).reshape(3, 20, 16), overwrite=True)
    elif name == "map.pfm":
        write_pfm(path, np.linspace(0, 1, 30 * 20, dtype=np.float32).reshape(20, 30), overwrite=True)
    elif name == "map.tif":
        write_map(path, np.linspace(0, 1, 30 * 20, dtype=np.float32).reshape(20, 30), overwrite=True)
    elif name == "calibration.json":
        return (REPO / "sample_data" / "ici" / "calibration.json").read_bytes()
    elif name == "spaces.json":
        return (REPO / "sample_data" / "parking" / "spaces.json").read_bytes()
    elif name == "model.json":
        return json.dumps({"format": "ici-occupancy-model", "slope": 40, "threshold": 0.15, "min_visible": 0.25,
                           "min_evidence": 20}).encode()
    return path.read_bytes()


def _check(reader, path: Path) -> None:
    import resource

    # a corrupt header must not make a reader allocate gigabytes: with 8 GiB of address space to spare such a
    # reader fails this test with MemoryError instead of having the kernel kill the whole test run
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    in_use = next(int(line.split()[1]) << 10 for line in open("/proc/self/status") if line.startswith("VmSize"))
    cap = in_use + (8 << 30)  # 8 GiB more than the test process holds already
    resource.setrlimit(resource.RLIMIT_AS, (cap if hard == resource.RLIM_INFINITY else min(cap, hard), hard))
    try:
        reader(path)
    except IciError as error:
        assert str(error).strip() and "\n" not in str(error).strip()
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@pytest.mark.parametrize("name", list(_readers()))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=4096))
def test_random_bytes_never_crash_a_reader(tmp_path, name, data):
    path = tmp_path / name
    path.write_bytes(data)
    if name == "capture.tif":
        path.with_suffix(".json").write_text('{"sensor_rows": [100, 200, 300]}')
    _check(_readers()[name], path)


@pytest.mark.parametrize("name", list(_readers()))
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_valid_files_never_crash_a_reader(tmp_path, name, data):
    original = bytearray(_valid_bytes(name, tmp_path))
    edits = data.draw(st.lists(st.tuples(st.integers(0, max(len(original) - 1, 0)), st.integers(0, 255)),
                               min_size=1, max_size=8))
    for position, value in edits:
        original[position] = value
    if data.draw(st.booleans()):
        original = original[: data.draw(st.integers(0, len(original)))]
    path = tmp_path / name
    path.write_bytes(bytes(original))
    if name == "capture.tif":
        path.with_suffix(".json").write_text('{"sensor_rows": [100, 200, 300]}')
    _check(_readers()[name], path)


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_leave_no_staging_folder(tmp_path, signame):
    """cron, systemd and CI stop a job with SIGTERM (a closed terminal sends SIGHUP): the command says so, exits
    128 + the signal's number and leaves neither the output nor its hidden staging folder."""
    import signal
    import time

    number = getattr(signal, signame)
    process = subprocess.Popen([sys.executable, "-m", "ici_cli", "simulate", "ici", str(tmp_path / "out")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any(p.name.startswith(".out.tmp-") for p in tmp_path.iterdir()):
        time.sleep(0.05)  # stop it once it is writing
    process.send_signal(number)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 128 + number, stderr
    assert f"stopped by {signame}" in stderr and "Traceback" not in stderr
    assert list(tmp_path.iterdir()) == []
