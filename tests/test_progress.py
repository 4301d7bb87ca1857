"""Progress bars: on stderr when it is a terminal, never under -q or --json, never in a pipe (cron jobs, CI)."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

from conftest import REPO

ICI = [sys.executable, "-m", "ici_cli"]
SAMPLE = REPO / "sample_data" / "ici"


def _on_terminal(*args) -> tuple[str, str, int]:
    """Run ici with stderr on a pseudo-terminal of 120 columns; returns (stderr, stdout, exit code)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    process = subprocess.Popen([*ICI, *map(str, args)], stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    process.wait()
    os.close(master)
    return seen.decode(errors="replace"), process.stdout.read().decode(), process.returncode


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    work = tmp_path_factory.mktemp("progress")
    subprocess.run([*ICI, "rectify", SAMPLE / "capture.tif", "--calib", SAMPLE / "calibration.json", "-o",
                    work / "r"], check=True, capture_output=True)
    return work, work / "r" / "rectified.tif"


def test_a_terminal_sees_the_matching_progress(stack):
    work, rectified = stack
    stderr, stdout, code = _on_terminal("match", "--views", rectified, "--vertical", "--height-range-mm", "-0.5,3",
                                        "-o", work / "m1")
    assert code == 0
    # the coarse search's costs count bands of rows (every view's cost of a band at once), the refinement tiles
    assert "matching costs" in stderr and "band" in stderr and "refining" in stderr
    assert "matched into" in stdout  # the result line stays on stdout


@pytest.mark.parametrize("flag", ["-q", "--json"])
def test_quiet_and_json_show_no_bar(stack, flag):
    work, rectified = stack
    stderr, stdout, code = _on_terminal(flag, "match", "--views", rectified, "--vertical", "--height-range-mm",
                                        "-0.5,3", "-o", work / f"m{flag}")
    assert code == 0
    assert "matching costs" not in stderr and "refining" not in stderr
    if flag == "--json":
        assert json.loads(stdout)["status"] == "done"


def test_a_pipe_shows_no_bar(stack):
    work, rectified = stack
    run = subprocess.run([*ICI, "match", "--views", rectified, "--vertical", "--height-range-mm", "-0.5,3", "-o",
                          work / "m_pipe"], capture_output=True, text=True)
    assert run.returncode == 0
    assert run.stderr == ""


def test_a_terminal_sees_the_vacancy_reconstruction(tmp_path):
    sample = REPO / "sample_data" / "parking"
    stderr, stdout, code = _on_terminal("vacancy", "--spaces", sample / "spaces.json", "--pair", sample / "left.png",
                                        sample / "right.png", "--calib", sample / "calibration.json", "-o",
                                        tmp_path / "v")
    assert code == 0
    assert "reconstructing" in stderr and "/3 [" in stderr  # stages of 3
    assert "faculty:" in stdout
