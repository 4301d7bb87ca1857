"""ici report: one self-contained HTML page of outputs and workspaces, checked in a real (headless) browser."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli

from conftest import LINE_SCAN_PIPELINE, REPO

ORTHOGONAL = REPO / "sample_data" / "orthogonal"
ICI = REPO / "sample_data" / "ici"
BROWSER = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """A fusion chain on the orthogonal sample and the line-scan chain on the ICI sample, as a user runs them."""
    work = tmp_path_factory.mktemp("report")
    run("match", ORTHOGONAL / "reference.png", ORTHOGONAL / "right.png", "--min-disparity", 8, "--max-disparity", 43,
        "-o", work / "h")
    run("match", ORTHOGONAL / "reference.png", ORTHOGONAL / "bottom.png", "--vertical", "--min-disparity", 8,
        "--max-disparity", 43, "-o", work / "v")
    run("fuse", work / "h", work / "v", "--calib", ORTHOGONAL / "calibration.json", "-o", work / "fused")
    run("rectify", ICI / "capture.tif", "--calib", ICI / "calibration.json", "-o", work / "ici" / "rectified")
    run("match", "--views", work / "ici" / "rectified" / "rectified.tif", "--vertical", "--height-range-mm",
        "-0.5,3", "-o", work / "ici" / "heights")
    run("export-pointcloud", work / "ici" / "heights", "--calib", ICI / "calibration.json", "--stack",
        work / "ici" / "rectified" / "rectified.tif", "-o", work / "ici" / "points")
    return work


def _images(page: str) -> list[str]:
    return re.findall(r'<img[^>]*src="([^"]*)"', page)


def test_a_page_of_one_output_is_self_contained(outputs, tmp_path):
    run("report", outputs / "fused", "-o", tmp_path / "fused.html")
    page = (tmp_path / "fused.html").read_text()
    sources = _images(page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)  # nothing to fetch
    assert "Fault score of the horizontal pair" in page and "Fault score of the vertical pair" in page
    assert "Parameters" in page and "Time" in page and "px</span>" in page  # the disparity's colour bar unit


def test_a_folder_of_outputs_shows_heights_in_micrometres(outputs, tmp_path):
    run("report", outputs / "ici", "-o", tmp_path / "ici.html")
    page = (tmp_path / "ici.html").read_text()
    assert page.count("<h2>") == 3  # rectified, heights, points
    assert "Height above the stage" in page and "µm</span>" in page
    assert "Validity of the pixels" in page  # the match's validity.tif reasons
    assert "Rectified reference view" in page


def test_bad_paths_are_one_line_errors(outputs, tmp_path):
    missing = CliRunner().invoke(cli, ["report", str(tmp_path / "nothing"), "-o", str(tmp_path / "x.html")])
    assert missing.exit_code == 2 and "nothing" in missing.output and missing.output.strip().count("\n") == 0
    (tmp_path / "empty").mkdir()
    empty = CliRunner().invoke(cli, ["report", str(tmp_path / "empty"), "-o", str(tmp_path / "x.html")])
    assert empty.exit_code == 2 and "holds no ici output" in empty.output
    assert not (tmp_path / "x.html").exists()
    run("report", outputs / "h", "-o", tmp_path / "h.html")
    again = CliRunner().invoke(cli, ["report", str(outputs / "h"), "-o", str(tmp_path / "h.html")])
    assert again.exit_code == 2 and "--overwrite" in again.output


def _browser(page, tmp_path):
    """Load the page in headless Chromium: (how many images decoded / how many there are, the screenshot)."""
    if BROWSER is None:
        pytest.skip("no Chromium on this machine (scripts/setup.sh installs Debian's chromium as root)")
    flags = [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1400,1600"]
    dom = subprocess.run([*flags, "--virtual-time-budget=5000", "--dump-dom", page.as_uri()], capture_output=True,
                         text=True, timeout=120)
    counted = re.search(r'data-images="(\d+)/(\d+)"', dom.stdout)
    assert counted, dom.stderr[-2000:]
    shot = tmp_path / "shot.png"
    subprocess.run([*flags, f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120)
    import cv2

    return (int(counted.group(1)), int(counted.group(2))), cv2.imread(str(shot))


def test_the_page_renders_in_a_browser_with_every_image(outputs, tmp_path):
    run("report", outputs, "-o", tmp_path / "all.html")
    page = (tmp_path / "all.html").read_text()
    (decoded, total), shot = _browser(tmp_path / "all.html", tmp_path)
    assert total == len(_images(page)) > 10
    assert decoded == total  # every embedded PNG decodes
    assert shot is not None and shot.shape[:2] == (1600, 1400)
    # the first screen shows a height map, not a blank page: many colours, not one
    assert len(np.unique(shot.reshape(-1, 3)[::7], axis=0)) > 200


def test_run_writes_the_workspace_page_with_a_row_per_capture(tmp_path, small_ici):
    shutil.copytree(small_ici, tmp_path / "sample")
    for name in ("good", "broken"):
        folder = tmp_path / "captures" / name
        folder.mkdir(parents=True)
        for file in ("capture.tif", "capture.json"):
            shutil.copy(small_ici / file, folder / file)
    (tmp_path / "captures" / "broken" / "capture.tif").write_bytes(b"not a tiff")
    (tmp_path / "pipeline.toml").write_text(LINE_SCAN_PIPELINE.format(calib="sample/calibration.json"))
    result = CliRunner().invoke(cli, ["--json", "run", str(tmp_path / "pipeline.toml"),
                                      str(tmp_path / "captures" / "*"), "-o", str(tmp_path / "ws"), "--report"],
                                catch_exceptions=False)
    assert result.exit_code == 4  # one capture failed
    final = json.loads([line for line in result.stdout.splitlines() if '"final"' in line][-1])
    page = (tmp_path / "ws" / "report.html").read_text()
    assert final["report"].endswith("report.html")
    rows = re.findall(r"<tr><td>(\w+)</td><td class=\"(\w+)\">", page)
    assert sorted(rows) == [("broken", "failed"), ("good", "done")]
    assert "capture.tif" in page and "rectify" in page  # the failure's step and reason
    assert "Height above the stage" in page
