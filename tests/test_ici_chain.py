"""The line-scan chain's targets on the default sample (sample_data/ici): the whole chain a user runs, from our own
calibration to heights in µm, against the simulator's ground truth (ground_truth/objects.json)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli

from conftest import REPO

S = REPO / "sample_data" / "ici"


def run(*args):
    result = CliRunner().invoke(cli, ["--json", *map(str, args)])
    assert result.exit_code == 0, result.output
    return json.loads(result.output.strip().splitlines()[-1])


def _regions(objects: dict, coin_margin: float = 3.0, step_margin: float = 1.0) -> list[str]:
    """--roi-mm specs of every step (1 mm in from its edges) and coin (a box well inside the disc), and for each
    coin a strip of bare stage just downstream of it (how a user measures a coin's thickness)."""
    specs = []
    for s in objects["steps"]:
        (a0, a1), (b0, b1) = s["a_range_mm"], s["b_range_mm"]
        specs.append(f"step_{s['height_mm']}={a0 + step_margin},{b0 + step_margin},{a1 - step_margin},{b1 - step_margin}")
    for c in objects["coins"]:
        a, b = c["centre_ab_mm"]
        half = (c["diameter_mm"] / 2 - coin_margin) / np.sqrt(2)
        r = c["diameter_mm"] / 2
        specs.append(f"coin_{c['name']}={a - half},{b - half},{a + half},{b + half}")
        specs.append(f"stage_{c['name']}={a - r},{b + r + 0.5},{a + r},{b + r + 5.5}")
    return specs


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    work = tmp_path_factory.mktemp("ici_chain")
    run("calibrate", "ici", "--intrinsics", f"{S}/calibration_images/intrinsics/*.png", "--transport",
        S / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture", S / "capture.tif",
        "-o", work / "calib.json")
    heights = {}
    for label, flag in (("calibrated", []), ("uncalibrated", ["--uncalibrated"])):
        run("rectify", S / "capture.tif", "--calib", work / "calib.json", *flag, "-o", work / f"r_{label}")
        run("match", "--views", work / f"r_{label}" / "rectified.tif", "--vertical", "--min-disparity", -0.4,
            "--max-disparity", 1.4, "--disparity-step", 0.02, "--p1", 8, "-o", work / f"m_{label}")
        run("export-pointcloud", work / f"m_{label}", "--calib", work / "calib.json", "--stack",
            work / f"r_{label}" / "rectified.tif", "-o", work / f"p_{label}")
        heights[label] = work / f"p_{label}" / "height_map.tif"
    return work, heights, json.loads((S / "ground_truth" / "objects.json").read_text())["objects"]


def _measure(heightmap, objects):
    args = ["measure", heightmap]
    for spec in _regions(objects):
        args += ["--roi-mm", spec]
    return {r["name"]: r for r in run(*args)["regions"]}


@pytest.mark.slow
def test_steps_and_coins_of_the_default_sample(chain):
    work, heights, objects = chain
    regions = _measure(heights["calibrated"], objects)
    # staircase step heights within 10 µm RMS (truth: objects.json, 0.5 … 2.5 mm above the stage)
    errors = [regions[f"step_{s['height_mm']}"]["median_um"] - 1000 * s["height_mm"] for s in objects["steps"]]
    assert np.sqrt(np.mean(np.square(errors))) <= 10.0
    # coin thickness within 1 % (10 c: 1.93 mm, 2 c: 1.67 mm; Blaschitz et al. (AIT ICI)), measured against the stage beside it
    for coin in objects["coins"]:
        coin_top = regions[f"coin_{coin['name']}"]["median_um"]
        stage = regions[f"stage_{coin['name']}"]["median_um"]
        assert abs((coin_top - stage) / 1000 / coin["thickness_mm"] - 1) <= 0.01, coin["name"]


@pytest.mark.slow
def test_uncalibrated_is_clearly_worse(chain):
    # Blaschitz et al.'s comparison: without the lens and transport correction the sample's 2° skew ruins the match
    work, heights, objects = chain
    calibrated = _measure(heights["calibrated"], objects)
    uncalibrated = _measure(heights["uncalibrated"], objects)

    def rms(regions):
        return np.sqrt(np.mean([(regions[f"step_{s['height_mm']}"]["median_um"] - 1000 * s["height_mm"]) ** 2
                                for s in objects["steps"]]))

    assert rms(uncalibrated) > 20 * max(rms(calibrated), 5.0)


@pytest.mark.slow
def test_a_belt_running_towards_minus_v(tmp_path):
    """A rig whose belt carries the objects up the image (t ≈ (0, −1, 0)): the virtual plane keeps +u across
    the belt and the baselines carry the belt's sign, so rectify, match and export give the same heights as
    for a belt towards +v (steps within 10 µm RMS, coins within 1 %: the chain's targets)."""
    folder = tmp_path / "reversed"
    run("simulate", "ici", folder, "--transport-sign", -1)
    run("calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--transport",
        folder / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture",
        folder / "capture.tif", "-o", tmp_path / "calib.json")
    run("rectify", folder / "capture.tif", "--calib", tmp_path / "calib.json", "-o", tmp_path / "r")
    sidecar = json.loads((tmp_path / "r" / "rectified.json").read_text())
    assert min(sidecar["height_per_disparity_mm"]) > 0
    _assert_the_chains_targets(tmp_path, tmp_path / "calib.json",
                               json.loads((folder / "ground_truth" / "objects.json").read_text())["objects"])


def _assert_the_chains_targets(work, calib, objects) -> None:
    """Match the rectified stack in WORK/r and export its height map (the defaults, heights −0.5 … 3 mm): steps
    within 10 µm RMS and coins within 1 % against the stage beside them (objects.json; Blaschitz et al.)."""
    run("match", "--views", work / "r" / "rectified.tif", "--vertical", "--height-range-mm", "-0.5,3", "-o",
        work / "m")
    run("export-pointcloud", work / "m", "--calib", calib, "--stack", work / "r" / "rectified.tif", "-o", work / "p")
    regions = _measure(work / "p" / "height_map.tif", objects)
    errors = [regions[f"step_{s['height_mm']}"]["median_um"] - 1000 * s["height_mm"] for s in objects["steps"]]
    assert np.sqrt(np.mean(np.square(errors))) <= 10.0
    for coin in objects["coins"]:
        thickness = regions[f"coin_{coin['name']}"]["median_um"] - regions[f"stage_{coin['name']}"]["median_um"]
        assert abs(thickness / 1000 / coin["thickness_mm"] - 1) <= 0.01, coin["name"]


@pytest.mark.slow
def test_views_that_differ_in_exposure_and_lighting(chain, tmp_path):
    """Each sensor row of a multi-line-scan camera sees the part under its own angle, so with directional light
    its views differ in brightness: here every view of the sample capture gets its own gain (0.6 … 1.4), offset
    (±15 grey levels), tone curve (γ 0.7 … 1.4) and a vignetting of up to 30 % centred elsewhere across the belt.
    The chain keeps its targets: steps within 10 µm RMS and coins within 1 % (objects.json; Blaschitz et al.)."""
    import tifffile

    work, _, objects = chain
    pages = tifffile.imread(S / "capture.tif").astype(np.float64)  # (views, triggers, width)
    n, _, width = pages.shape
    order = np.random.default_rng(1).permutation(n)  # the changes in no particular order of the rows
    x = np.linspace(-1.0, 1.0, width)
    for k in range(n):
        gain, offset, gamma = (np.linspace(0.6, 1.4, n)[order[k]], np.linspace(-15, 15, n)[order[-1 - k]],
                               np.linspace(0.7, 1.4, n)[k])
        centre = -0.3 + 0.6 * order[k] / (n - 1)
        shading = 1.0 - 0.3 * ((x - centre) / (1.0 + abs(centre))) ** 2
        pages[k] = 255.0 * (np.clip(pages[k] * gain + offset, 0, 255) / 255.0) ** gamma * shading[None, :]
    folder = tmp_path / "lit"
    folder.mkdir()
    tifffile.imwrite(folder / "capture.tif", np.clip(np.round(pages), 0, 255).astype(np.uint8))
    (folder / "capture.json").write_text((S / "capture.json").read_text())
    run("rectify", folder / "capture.tif", "--calib", work / "calib.json", "-o", tmp_path / "r")
    _assert_the_chains_targets(tmp_path, work / "calib.json", objects)
