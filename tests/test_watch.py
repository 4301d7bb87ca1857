"""ici run --watch: captures processed as they arrive, half-copied folders left until complete, a bad capture
survived, one watcher per workspace, an idle exit, and SIGTERM with nothing half-written."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from conftest import LINE_SCAN_PIPELINE



def _watcher(tmp_path, small_ici, *extra):
    (tmp_path / "pipeline.toml").write_text(LINE_SCAN_PIPELINE.format(calib=small_ici / "calibration.json"))
    (tmp_path / "incoming").mkdir(exist_ok=True)
    return subprocess.Popen([sys.executable, "-m", "ici_cli", "--json", "run", str(tmp_path / "pipeline.toml"),
                             "--watch", str(tmp_path / "incoming"), "-o", str(tmp_path / "ws"), "--settle", "0.6",
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _capture(folder, small_ici):
    folder.mkdir(parents=True)
    for name in ("capture.tif", "capture.json"):
        shutil.copy(small_ici / name, folder / name)
    return folder


def _wait_for(predicate, seconds=60.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return False


def test_captures_are_processed_as_they_arrive(tmp_path, small_ici):
    watcher = _watcher(tmp_path, small_ici, "--idle-exit", "3")
    try:
        # renamed into place, as a camera PC should deliver: complete at once
        _capture(tmp_path / "staging" / "part1", small_ici).rename(tmp_path / "incoming" / "part1")
        # copied slowly: the sidecar first, the image in pieces over 2.5 s (longer than the settle time)
        slow = tmp_path / "incoming" / "part2"
        slow.mkdir()
        shutil.copy(small_ici / "capture.json", slow / "capture.json")
        data = (small_ici / "capture.tif").read_bytes()
        with open(slow / "capture.tif", "wb") as handle:
            for start in range(0, len(data), len(data) // 6 + 1):
                handle.write(data[start:start + len(data) // 6 + 1])
                handle.flush()
                time.sleep(0.4)
        # a broken capture: recorded as failed, the watcher goes on
        broken = tmp_path / "staging" / "broken"
        broken.mkdir()
        (broken / "capture.tif").write_bytes(b"not a tiff")
        shutil.copy(small_ici / "capture.json", broken / "capture.json")
        broken.rename(tmp_path / "incoming" / "broken")
        out, err = watcher.communicate(timeout=240)
    finally:
        watcher.kill()
    assert watcher.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    records = {r["capture"]: r for r in lines if "capture" in r}
    assert records["part1"]["status"] == "done" and records["part2"]["status"] == "done"
    assert records["broken"]["status"] == "failed" and "capture.tif" in records["broken"]["error"]
    assert all(0 < r["latency_s"] < 120 for r in records.values())
    assert lines[-1]["final"] and lines[-1]["summary"] == {"done": 2, "skipped": 0, "failed": 1}
    for part in ("part1", "part2"):  # the slow copy was taken whole, not half
        assert (tmp_path / "ws" / part / "manifest.json").is_file()
        assert (tmp_path / "ws" / part / "export-pointcloud" / "height_map.tif").is_file()


def test_a_second_watcher_on_the_workspace_refuses(tmp_path, small_ici):
    first = _watcher(tmp_path, small_ici, "--idle-exit", "30")
    try:
        assert _wait_for(lambda: (tmp_path / "ws" / ".ici-run.lock").exists())
        time.sleep(0.5)
        second = _watcher(tmp_path, small_ici, "--idle-exit", "1")
        out, err = second.communicate(timeout=60)
        assert second.returncode == 2
        assert "ws" in err and err.strip().count("\n") == 0
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert first.returncode == 128 + signal.SIGTERM  # stopped while watching: says so, exit 143
    leftovers = [p for p in (tmp_path / "ws").rglob(".*") if ".tmp" in p.name]
    assert not leftovers


@pytest.mark.skipif(not hasattr(os, "fork"), reason="POSIX signals")
def test_sigterm_while_a_capture_is_processed_leaves_nothing_half_written(tmp_path, small_ici):
    watcher = _watcher(tmp_path, small_ici, "--idle-exit", "30")
    try:
        _capture(tmp_path / "staging" / "part", small_ici).rename(tmp_path / "incoming" / "part")
        # stop it as soon as a step folder is being staged
        assert _wait_for(lambda: any(".tmp" in p.name for p in (tmp_path / "ws").rglob(".*")), 60)
        watcher.send_signal(signal.SIGTERM)
        out, err = watcher.communicate(timeout=60)
    finally:
        watcher.kill()
    assert watcher.returncode == 128 + signal.SIGTERM, err
    assert not [p for p in (tmp_path / "ws").rglob(".*") if ".tmp" in p.name]
    assert not (tmp_path / "ws" / "part" / "manifest.json").exists()  # the capture is not recorded as done


@pytest.mark.parametrize("extra", [["--executor", "dask"], ["--executor", "process"],
                                   ["--scheduler", "tcp://127.0.0.1:8786"]])
def test_watch_refuses_an_executor_it_would_not_use(tmp_path, extra):
    """--watch processes each capture in its own process: an --executor or --scheduler given with it was ignored
    without a word; now it is a usage error (exit 2, one line) and nothing is created."""
    from click.testing import CliRunner

    from ici_cli.cli.main import cli

    (tmp_path / "pipeline.toml").write_text("[pipeline]\nsteps = ['match']\n")
    (tmp_path / "incoming").mkdir()
    result = CliRunner().invoke(cli, ["run", str(tmp_path / "pipeline.toml"), "--watch", str(tmp_path / "incoming"),
                                      "-o", str(tmp_path / "ws"), *extra])
    assert result.exit_code == 2 and "give no --executor or --scheduler" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "ws").exists()
